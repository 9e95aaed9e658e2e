"""The export never destroys before it succeeds, and its options and inputs are checked.

The corpus (and the BIDS dataset) is built beside ``--out`` and swapped in at the
end; a folder that is not an export is never replaced; a bad first trial does
not decide the session's head frame; NaN frames and clipped audio are counted;
out-of-bounds options, corrupt corpus files and a garbage scheduler address are
one line each.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from emacap.cli.main import main
from emacap.cli.simulate import write_session
from emacap.errors import UsageError
from emacap.export import ExportSettings, check_corpus, export_corpus
from emacap.export.bids import export_bids
from emacap.formats import read_recording
from emacap.formats.pos import write_pos
from emacap.formats.wav import read_wav, write_wav
from emacap.simulators import SimConfig

TRIALS = 3


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("safety") / "S"
    write_session(out, SimConfig(seed=4), TRIALS, 1.0)
    return out


def _copy(session: Path, to: Path) -> Path:
    shutil.copytree(session, to)
    return to


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _blank(pos: Path, sensors: tuple[str, ...], frames: slice = slice(None)) -> None:
    """Set ``sensors`` (by name) to NaN over ``frames`` of the trial ``pos``."""
    rec = read_recording(pos)
    positions = rec.frames.positions.copy()
    positions[frames, [rec.layout.find(n) for n in sensors]] = np.nan
    write_pos(pos, dataclasses.replace(rec.frames, positions=positions), rec.rate_hz,
              version="V003", layout=rec.layout, info=rec.info)  # fmt: skip


def _leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


def test_force_never_replaces_a_folder_that_is_no_corpus(session: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    mine = tmp_path / "mine"
    for name in ("audio/take1.wav", "ema/take1.npy", "notes.txt"):
        (mine / name).parent.mkdir(parents=True, exist_ok=True)
        (mine / name).write_text("the user's own")
    before = _tree(mine)
    with pytest.raises(UsageError, match=r"no corpus.json: not an emacap corpus.*not even with"):
        export_corpus([session], mine, force=True, workers=1)
    assert main(["export", str(session), "--out", str(mine), "--force", "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(mine) in err[0] and "--force" in err[0], err
    assert _tree(mine) == before and not _leftovers(tmp_path)


def test_a_failed_export_leaves_out_as_it_was(session: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    export_corpus([session], out, ExportSettings(), workers=1)
    before = _tree(out)
    # fails in the utterances' own export, after the work has begun
    with pytest.raises(UsageError, match="landmarks: XX not in the layout"):
        export_corpus([session], out, ExportSettings(landmarks=("TT", "XX")), force=True,
                      workers=1)  # fmt: skip
    assert _tree(out) == before and not _leftovers(tmp_path)
    # the retry is not refused: the folder is still the corpus it was
    export_corpus([session], out, ExportSettings(), workers=1)
    assert _tree(out) == before


def test_a_reexport_holds_only_its_own_utterances(session: Path, tmp_path: Path) -> None:
    src = _copy(session, tmp_path / "S")
    out = tmp_path / "c"
    export_corpus([src], out, workers=1)
    assert len(list((out / "ema").iterdir())) == TRIALS
    manifest = json.loads((src / "session.json").read_text())
    manifest["trials"][-1]["status"] = "bad"
    (src / "session.json").write_text(json.dumps(manifest))
    report = export_corpus([src], out, workers=1)
    ids = {json.loads(line)["id"] for line in (out / "manifest.jsonl").read_text().splitlines()}
    assert report.exported == len(ids) == TRIALS - 1
    for sub in ("audio", "ema"):
        assert {p.stem for p in (out / sub).iterdir()} == ids
    assert check_corpus(out).ok


def test_a_bad_first_trial_does_not_decide_the_session(session: Path, tmp_path: Path) -> None:
    src = _copy(session, tmp_path / "S")
    _blank(src / "trials" / "0001.pos", ("UI", "LMA"))
    report = export_corpus([src], tmp_path / "c", workers=1)
    assert report.exported == TRIALS - 1
    assert [s["id"] for s in report.skipped] == ["S_0001"]
    assert "Ch11" in report.skipped[0]["reason"]  # its own references, by its own cause
    assert any("head frame from 0002.pos" in n["note"] and "0001.pos" in n["note"]
               for n in report.notes if n["id"] == "S")  # fmt: skip


@pytest.fixture(scope="module")
def with_nan(session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = _copy(session, tmp_path_factory.mktemp("nan") / "S")
    _blank(src / "trials" / "0002.pos", ("TT",), slice(50, 100))
    return src


def test_nan_frames_kept_are_counted_noted_and_pass_the_check(with_nan: Path,
                                                              tmp_path: Path) -> None:  # fmt: skip
    out = tmp_path / "keep"
    report = export_corpus([with_nan], out, workers=1)
    entries = {json.loads(line)["id"]: json.loads(line)
               for line in (out / "manifest.jsonl").read_text().splitlines()}  # fmt: skip
    n = entries["S_0002"]["qa"]["nan_frames"]
    assert 8 <= n <= 12 and entries["S_0001"]["qa"]["nan_frames"] == 0  # 0.2 s at 50 frames/s
    assert json.loads((out / "corpus.json").read_text())["counts"]["nan_frames"] == n
    assert any(x["id"] == "S_0002" and f"{n} of " in x["note"] and "TT" in x["note"]
               for x in report.notes)  # fmt: skip
    assert check_corpus(out).ok  # what the export wrote and counted
    ema = out / "ema" / "S_0001.npy"
    a = np.load(ema)
    a[0, 0, 0] = np.nan  # one NaN the manifest does not count
    np.save(ema, a)
    problems = check_corpus(out).problems  # (and the train statistics change with it)
    assert problems[0] == "S_0001: 1 frame(s) hold NaN; the manifest counts 0"


def test_nan_frames_skipped_or_interpolated(with_nan: Path, tmp_path: Path) -> None:
    report = export_corpus([with_nan], tmp_path / "skip", ExportSettings(nan="skip"), workers=1)
    assert [s["id"] for s in report.skipped] == ["S_0002"]
    assert "hold NaN" in report.skipped[0]["reason"] and "nan=skip" in report.skipped[0]["reason"]
    out = tmp_path / "interp"
    export_corpus([with_nan], out, ExportSettings(nan="interpolate"), workers=1)
    e = next(json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()
             if json.loads(line)["id"] == "S_0002")  # fmt: skip
    assert e["qa"]["nan_frames"] == 0 and 8 <= e["qa"]["interpolated_frames"] <= 12
    assert np.isfinite(np.load(out / "ema" / "S_0002.npy")).all() and check_corpus(out).ok


@settings(max_examples=60, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(2, 40), st.integers(1, 3), st.just(3)),
              elements=st.floats(-50, 50, width=32)),
       st.data())  # fmt: skip
def test_interpolation_fills_only_the_lost_frames(ema: np.ndarray, data: st.DataObject) -> None:
    from emacap.export.corpus import _apply_nan_policy

    lost = data.draw(arrays(np.bool_, ema.shape[:2]))
    x = ema.copy()
    x[lost] = np.nan
    s = ExportSettings(landmarks=tuple(f"L{i}" for i in range(ema.shape[1])), nan="interpolate")
    notes: list[str] = []
    out, filled, skip = _apply_nan_policy(x, s, notes)
    if lost.all(axis=0).any():
        assert skip is not None and "never tracked" in skip
        return
    assert skip is None and filled == int(lost.any(axis=1).sum()) and np.isfinite(out).all()
    np.testing.assert_array_equal(out[~lost], ema[~lost])  # tracked frames untouched
    lo, hi = np.nanmin(x, axis=0), np.nanmax(x, axis=0)  # linear: within the tracked range
    assert (out >= lo - 1e-3).all() and (out <= hi + 1e-3).all()
    assert bool(notes) == bool(filled)


def test_clipping_by_the_pcm16_conversion_is_counted(session: Path, tmp_path: Path) -> None:
    src = _copy(session, tmp_path / "S")
    wav = src / "trials" / "0001.wav"
    audio, rate = read_wav(wav)
    audio[:, 0] *= 50.0  # a float source far beyond full scale
    write_wav(wav, audio, rate, subtype="FLOAT")
    out = tmp_path / "c"
    report = export_corpus([src], out, workers=1)
    e = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    n = e["qa"]["clipped_samples"]
    assert n > 0 and any(x["id"] == "S_0001" and "clipped by the PCM_16 conversion" in x["note"]
                         and f"{n} of {e['n_audio']}" in x["note"] for x in report.notes)  # fmt: skip
    assert json.loads((out / "corpus.json").read_text())["counts"]["clipped_samples"] == n
    flt = tmp_path / "f"
    export_corpus([src], flt, ExportSettings(audio_subtype="FLOAT"), workers=1)
    assert json.loads((flt / "corpus.json").read_text())["counts"]["clipped_samples"] == 0


@pytest.mark.parametrize(("option", "message"), [
    (["--audio-rate", "1e9"], "--audio-rate: 1e+09 Hz is not within 0 < rate <= 192000 Hz"),
    (["--frame-rate", "1000"], "--frame-rate: 1000 frames/s is above the 250 Hz EMA rate"),
    (["--workers", "0"], "--workers: 0 is not within 1..512"),
    (["--status", "banana"], "--status: 'banana': choose among"),
    (["--split", "0"], "--split: 0 is not within 0 < fraction <= 1"),
    (["--seed", "-1"], "--seed: -1 is not a whole number within 0..4294967295"),
    (["--format", "bids", "--status", "ok,banana"], "--status: 'banana': choose among"),
    (["--format", "bids", "--workers", "0"], "--workers: 0 is not within 1..512"),
])  # fmt: skip
def test_out_of_bounds_options_are_one_line(option: list[str], message: str, session: Path,
                                            tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    rc = main(["export", str(session), "--out", str(tmp_path / "o"), *option])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "o").exists() and not _leftovers(tmp_path)


@pytest.mark.parametrize(("name", "keep"), [
    ("ema/S_0002.npy", 0), ("ema/S_0002.npy", 100), ("audio/S_0002.wav", 20),
])  # fmt: skip
def test_check_names_a_truncated_file(name: str, keep: int, session: Path, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "c"
    export_corpus([session], out, workers=1)
    f = out / name
    f.write_bytes(f.read_bytes()[:keep])
    assert main(["export", "--check", str(out)]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"problem: S_0002: {name} is truncated or corrupt")
    assert lines[1] == f"{out}: {TRIALS} utterance(s), 1 problem(s)"


def test_a_garbage_scheduler_is_one_line(session: Path, tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed")
    r = subprocess.run([sys.executable, "-m", "emacap", "export", str(session), "--out",
                        str(tmp_path / "o"), "--scheduler", "garbage"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "emacap export: error: --scheduler: 'garbage' is not a scheduler address (missing port "
        "number in address 'garbage'); give tcp://HOST:PORT"], r.stderr
    assert not (tmp_path / "o").exists()


def test_bids_never_replaces_a_foreign_folder_and_a_failed_export_keeps_the_old(
    session: Path, tmp_path: Path
) -> None:
    mine = tmp_path / "mine"
    (mine / "sub-01").mkdir(parents=True)
    (mine / "sub-01" / "data.tsv").write_text("the user's own")
    with pytest.raises(UsageError, match=r"no dataset_description.json: not a BIDS dataset"):
        export_bids([session], mine, force=True, workers=1)
    assert (mine / "sub-01" / "data.tsv").read_text() == "the user's own"
    out = tmp_path / "ds"
    export_bids([session], out, workers=1)
    before = _tree(out)
    broken = _copy(session, tmp_path / "broken")
    for pos in (broken / "trials").glob("*.pos"):
        pos.write_bytes(b"AG50xDATA_V003\ngarbage")
    with pytest.raises(UsageError, match="no trial could be written"):
        export_bids([broken], out, force=True, workers=1)
    assert _tree(out) == before and not _leftovers(tmp_path)


_HOLD_STAGED = """
import os, sys
from pathlib import Path
from emacap.export.staging import staged
out = Path(sys.argv[1])
with staged(out) as work:
    (work / "half.npy").write_bytes(b"x" * 1000)
    if sys.argv[2] == "cut":  # the two-rename swap, killed between its renames
        os.replace(out, work / ".replaced")
    print(work, flush=True)
    sys.stdin.read()
"""


def _killed_inside_staged(out: Path, how: str) -> Path:
    """A real export process SIGKILLed inside :func:`staged`: its temporary folder."""
    p = subprocess.Popen([sys.executable, "-c", _HOLD_STAGED, str(out), how],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    work = Path(p.stdout.readline().strip())  # it is inside staged() now
    p.kill()
    p.wait()
    p.stdin.close(), p.stdout.close()
    return work


def test_a_sigkilled_exports_folder_is_removed_by_the_next_export(session: Path,
                                                                  tmp_path: Path) -> None:  # fmt: skip
    out = tmp_path / "c"
    export_corpus([session], out, ExportSettings(), workers=1)
    before = _tree(out)
    work = _killed_inside_staged(out, "plain")
    assert work.is_dir() and work.parent == tmp_path and _tree(out) == before
    export_corpus([session], out, ExportSettings(), force=True, workers=1)
    assert not work.exists() and not _leftovers(tmp_path) and _tree(out) == before


def test_a_swap_cut_between_its_renames_is_put_back_before_anything_else(
    session: Path, tmp_path: Path
) -> None:
    from emacap.export.staging import staged

    out = tmp_path / "c"
    export_corpus([session], out, ExportSettings(), workers=1)
    before = _tree(out)
    work = _killed_inside_staged(out, "cut")
    assert not out.exists() and (work / ".replaced" / "corpus.json").is_file()
    with staged(out):  # the next export's first step
        assert _tree(out) == before
    assert not work.exists() and not _leftovers(tmp_path)


def test_a_running_exports_folder_is_left_alone(tmp_path: Path) -> None:
    from emacap.export.staging import staged

    out = tmp_path / "c"
    with staged(out) as mine, staged(out) as other:  # two at once: neither removes the other
        assert mine.is_dir() and other.is_dir() and mine != other


def test_the_swap_exchanges_the_folders_in_one_step_on_linux(tmp_path: Path) -> None:
    from emacap.export.staging import _exchange

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "new").write_text("n"), (b / "old").write_text("o")
    if not _exchange(a, b):
        pytest.skip("this kernel or file system cannot exchange two paths")
    assert [p.name for p in b.iterdir()] == ["new"] and [p.name for p in a.iterdir()] == ["old"]
