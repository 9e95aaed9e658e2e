"""BIDS motion (issue 12): a simulated session → a dataset that the official
bids-validator passes → read back bit-exact, with names, roles, frame and provenance;
bad folders refused in one line; the float text round trip under hypothesis."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from emacap.cli.main import main
from emacap.cli.simulate import write_session
from emacap.errors import FormatError, UsageError
from emacap.export.bids import export_bids
from emacap.formats import read_recording, write_recording
from emacap.formats.bids import BidsName, format_floats, motion_files, read_motion
from emacap.formats.bids_dataset import (
    VALIDATOR_VERSION,
    check_dataset,
    find_validator,
    read_bids,
    run_validator,
)
from emacap.model import ChannelRole
from emacap.recording_info import CoordinateFrame, Interval
from emacap.simulators import SimConfig

ROOT = Path(__file__).resolve().parents[1]
#: The warnings docs/bids.md explains; any other is new and must be looked at.
#: (MISSING_SESSION: the two subjects here have different session labels.)
DOCUMENTED_WARNINGS = {"CUSTOM_COLUMN_WITHOUT_DESCRIPTION", "NO_AUTHORS", "MISSING_SESSION"}


@pytest.fixture(scope="module")
def validator() -> Path:
    """The official validator, as ``make test`` installs it; missing is a failure
    (CI must run it), unless EMACAP_NO_BIDS_VALIDATOR says this machine has none."""
    exe = find_validator()
    if exe is None:
        if os.environ.get("EMACAP_NO_BIDS_VALIDATOR"):
            pytest.skip("EMACAP_NO_BIDS_VALIDATOR is set: no bids-validator here")
        pytest.fail("bids-validator is not installed: run scripts/bids-validator.sh "
                    "(make test does), or set EMACAP_BIDS_VALIDATOR")  # fmt: skip
    return exe


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A simulated session (subject "P-01": not a BIDS label as it stands) and a
    single occlusal-frame trial with untracked frames and seventh .pos values."""
    root = tmp_path_factory.mktemp("bids-src")
    session = root / "P-01-20261217T052026"
    write_session(session, SimConfig(seed=5), 2, 0.6, subject="P-01")
    rec = read_recording(session / "trials" / "0002.pos")
    rec.frames = rec.frames.copy()  # the reader's arrays are a read-only memory map
    rec.frames.positions[10:14, 4] = np.nan  # TT untracked for 4 frames
    rec.frames.extra[:, 0] = np.linspace(-1, 1, len(rec.frames), dtype=np.float32)
    rec.info = rec.info.replace(frame=CoordinateFrame.OCCLUSAL)
    (root / "loose").mkdir()
    write_recording(root / "loose" / "take1.pos", rec)
    return {"session": session, "single": root / "loose" / "take1.pos"}


@pytest.fixture(scope="module")
def dataset(sources: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bids") / "ds"
    report = export_bids([sources["session"], sources["single"]], out, textgrid=True)
    assert report.to_dict() == {"out": str(out), "subjects": 2, "sessions": 2,
                                "recordings": 3, "skipped": []}  # fmt: skip
    return out


def _runs(root: Path) -> list[Path]:
    return sorted(root.rglob("*_motion.tsv"))


def test_one_process_writes_the_same_bytes_as_the_pool(dataset: Path, sources: dict[str, Path],
                                                        tmp_path: Path) -> None:  # fmt: skip
    out = tmp_path / "ds"
    export_bids([sources["session"], sources["single"]], out, textgrid=True, workers=1)

    def files(root: Path) -> dict[str, bytes]:
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}

    assert files(out) == files(dataset) and len(files(out)) > 20


def test_the_official_validator_passes_the_dataset(dataset: Path, validator: Path) -> None:
    result = run_validator(dataset, validator=validator)
    assert result.errors == (), [e.one_line() for e in result.errors]
    assert {w.key for w in result.warnings} <= DOCUMENTED_WARNINGS


def test_layout_of_the_dataset(dataset: Path, sources: dict[str, Path]) -> None:
    names = [p.relative_to(dataset).as_posix() for p in _runs(dataset)]
    assert names == [
        "sub-P01/ses-20261217T052026/motion/sub-P01_ses-20261217T052026_task-reading_tracksys-EMA_run-1_motion.tsv",
        "sub-P01/ses-20261217T052026/motion/sub-P01_ses-20261217T052026_task-reading_tracksys-EMA_run-2_motion.tsv",
        "sub-loose/ses-loose/motion/sub-loose_ses-loose_task-reading_tracksys-EMA_run-1_motion.tsv",
    ]
    manifest = json.loads((sources["session"] / "session.json").read_text())
    scans = (dataset / "sub-P01/ses-20261217T052026/sub-P01_ses-20261217T052026_scans.tsv")
    rows = [line.split("\t") for line in scans.read_text().splitlines()]
    assert rows[0] == ["filename", "acq_time"]
    assert [r[1] for r in rows[1:]] == [t["started"] for t in manifest["trials"]]
    assert (dataset / "participants.tsv").read_text() == "participant_id\nsub-P01\nsub-loose\n"
    desc = json.loads((dataset / "dataset_description.json").read_text())
    assert desc["DatasetType"] == "raw" and desc["GeneratedBy"][0]["Name"] == "emacap"
    side = json.loads(next(dataset.rglob("sub-P01_*run-1_motion.json")).read_text())
    assert side["SamplingFrequency"] == 250.0 and side["MotionChannelCount"] == 16 * 6
    assert (side["POSChannelCount"], side["ORNTChannelCount"]) == (48, 32)
    grids = sorted(dataset.rglob("*_labels.TextGrid"))
    assert len(grids) == 3
    from emacap.formats.textgrid import read_textgrid

    tg = read_textgrid(grids[0])
    assert tg.text == manifest["trials"][0]["prompt"]["text"] and tg.end_s == pytest.approx(0.6)


def test_round_trip_is_bit_exact_with_names_roles_frame(
    dataset: Path, sources: dict[str, Path]
) -> None:
    originals = [sources["session"] / "trials" / "0001.pos",
                 sources["session"] / "trials" / "0002.pos", sources["single"]]  # fmt: skip
    for tsv, src in zip(_runs(dataset), originals, strict=True):
        a, b = read_recording(src), read_motion(tsv)
        for f in ("positions", "angles", "rms", "extra"):
            x, y = getattr(a.frames, f), getattr(b.frames, f)
            assert y.dtype == np.float32 and np.array_equal(x.view(np.uint32), y.view(np.uint32)), f
        assert b.rate_hz == a.rate_hz and b.layout == a.layout
        assert [c.role for c in b.layout][10:13] == [ChannelRole.REFERENCE] * 3
        assert b.info.frame == a.info.frame and b.info.text == a.info.text
        assert b.info.sync == a.info.sync and b.info.sync_channel == a.info.sync_channel
        assert b.info.provenance.steps == a.info.provenance.steps
        assert b.info.provenance.sources[:2] == (str(tsv), str(src))
        assert np.array_equal(a.audio, b.audio) and b.audio_rate_hz == a.audio_rate_hz
    single = read_motion(_runs(dataset)[2])
    assert single.frame is CoordinateFrame.OCCLUSAL
    assert np.isnan(single.frames.positions[10:14, 4]).all()
    files = motion_files(_runs(dataset)[2])
    rows = [r.split("\t") for r in files["channels.tsv"].read_text().splitlines()]
    assert rows[0][:5] == ["name", "component", "type", "tracked_point", "units"]
    assert rows[0][7:] == ["reference_frame", "role"] and {r[7] for r in rows[1:]} == {"occlusal"}
    assert rows[1][:6] == ["TD_x", "x", "POS", "TD", "mm", "tongue dorsum"]
    assert [r[0] for r in rows if r[0].endswith("_extra")] == ["TD_extra"]  # the only non-zero
    frame = json.loads(files["channels.json"].read_text())["reference_frame"]["Levels"]
    assert frame["occlusal"]["SpatialAxes"] == "ALS"


def test_read_bids_checks_then_reads_every_run(dataset: Path, validator: Path) -> None:
    got = read_bids(dataset, validator=validator)
    assert [n.stem for n, _ in got] == [p.name[: -len("_motion.tsv")] for p in _runs(dataset)]
    assert got[0][0] == BidsName("P01", "reading", "20261217T052026", run=1)


def _copy(dataset: Path, tmp_path: Path) -> Path:
    import shutil

    out = tmp_path / "ds"
    shutil.copytree(dataset, out)
    return out


def test_a_folder_failing_validation_gets_the_validators_reason_in_one_line(
    dataset: Path, tmp_path: Path, validator: Path
) -> None:
    ds = _copy(dataset, tmp_path)
    side = next(ds.rglob("*run-2_motion.json"))
    side.write_text(json.dumps({k: v for k, v in json.loads(side.read_text()).items()
                                if k != "SamplingFrequency"}))  # fmt: skip
    with pytest.raises(FormatError) as e:
        read_bids(ds, validator=validator)
    msg = str(e.value)
    assert "\n" not in msg and "bids-validator: JSON_SCHEMA_VALIDATION_ERROR" in msg
    assert side.name in msg


def test_without_the_validator_emacaps_own_reasons_name_file_and_line(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("EMACAP_BIDS_VALIDATOR", str(tmp_path / "no-validator"))
    assert find_validator() is None
    ds = _copy(dataset, tmp_path)
    assert check_dataset(ds) is None and len(read_bids(ds)) == 3
    run2 = _runs(ds)[1]
    lines = run2.read_text().splitlines()
    lines[6] = "\t".join(lines[6].split("\t")[:-1])  # line 7 loses its last column
    run2.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=rf"{re.escape(run2.name)}: line 7: 95 columns, but the "
                                          "channels.tsv lists 96 channels$"):  # fmt: skip
        read_bids(ds)
    lines[7] += "\t0"  # and line 8 has one too many: the same number of cells in all
    run2.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"line 7: 95 columns"):
        read_motion(run2)
    lines[7] = lines[5]
    lines[6] = lines[5].replace(lines[5].split("\t")[3], "x1", 1)
    run2.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"line 7: 'x1' is not a number or n/a"):
        read_motion(run2)
    motion_files(run2)["channels.tsv"].unlink()
    with pytest.raises(FormatError, match=r"missing .*_run-2_channels.tsv"):
        read_bids(ds)
    (ds / "dataset_description.json").unlink()
    with pytest.raises(FormatError, match="no dataset_description.json"):
        check_dataset(ds)


def test_export_refuses_a_full_folder_and_force_replaces_the_old_dataset(
    sources: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    export_bids([sources["single"]], out)
    with pytest.raises(UsageError, match=r"^out: .* is not empty; force=True"):
        export_bids([sources["session"]], out)
    report = export_bids([sources["session"]], out, force=True)
    assert report.recordings == 2 and not (out / "sub-loose").exists()


def test_statuses_tasks_and_unreadable_trials(tmp_path: Path) -> None:
    """A session read from a prompt file is its task; a trial marked bad is left out
    unless asked for; an unreadable trial is skipped with its reason."""
    from emacap.acquisition import Session

    session = tmp_path / "S2"
    write_session(session, SimConfig(seed=9), 3, 0.3, subject="S2")
    with Session.open(session) as s:
        s.set_status(2, "bad", note="coughed")
    manifest = json.loads((session / "session.json").read_text())
    manifest["protocol"]["source"] = "lists/rainbow-passage.txt"
    (session / "session.json").write_text(json.dumps(manifest))
    totals: list[int] = []
    report = export_bids([session], tmp_path / "a",
                         progress=lambda results, n: (totals.append(n), results)[1])  # fmt: skip
    assert totals == [2]
    runs = [p.name for p in _runs(tmp_path / "a")]
    assert runs == [f"sub-S2_ses-S2_task-rainbowpassage_tracksys-EMA_run-{i}_motion.tsv" for i in (1, 3)]
    assert report.recordings == 2
    assert export_bids([session], tmp_path / "b", statuses=("ok", "bad")).recordings == 3
    (session / "trials" / "0003.pos").write_bytes(b"AG50xDATA_V003\ngarbage")
    report = export_bids([session], tmp_path / "c")
    assert report.recordings == 1 and [k["id"] for k in report.skipped] == ["S2_0003"]
    assert "0003.pos" in report.skipped[0]["reason"]


def test_convert_to_and_from_a_motion_tsv(
    sources: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sub-01_task-reading_tracksys-EMA_run-3_motion.tsv"
    assert main(["convert", str(sources["single"]), str(out)]) == 0
    assert main(["convert", str(sources["single"]), str(out)]) == 2
    assert main(["convert", str(sources["single"]),
                 str(tmp_path / "sub-01_run-1_tracksys-EMA_motion.tsv")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].endswith(f"OUT: {out} exists (use --force to overwrite)")
    assert "not a BIDS motion file name" in err[1] and len(err) == 2
    back = tmp_path / "back.pos"
    assert main(["convert", str(out), str(back)]) == 0
    a, b = read_recording(sources["single"]), read_recording(back)
    assert np.array_equal(a.frames.to_pos_array().view(np.uint32),
                          b.frames.to_pos_array().view(np.uint32))  # fmt: skip
    assert b.layout == a.layout and b.frame is CoordinateFrame.OCCLUSAL


def test_rewriting_without_audio_leaves_no_stale_audio(sources: dict[str, Path],
                                                       tmp_path: Path) -> None:  # fmt: skip
    from emacap.formats.bids import write_motion

    out = tmp_path / "sub-01_task-reading_tracksys-EMA_motion.tsv"
    rec = read_recording(sources["single"])
    assert rec.audio is not None and motion_files(out)["audio.wav"] in write_motion(out, rec)
    rec.audio = None
    assert motion_files(out)["audio.wav"] not in write_motion(out, rec)
    assert not motion_files(out)["audio.wav"].exists() and read_motion(out).audio is None
    with pytest.raises(UsageError, match=r"^hardware: Colour \(the motion sidecar takes"):
        write_motion(out, rec, hardware={"Colour": "blue"})


def test_a_motion_tsv_emacap_did_not_write(tmp_path: Path) -> None:
    """Another tool's files: positions in cm, no angles, a role column, no _emacap.json."""
    stem = tmp_path / "sub-02_task-talk_tracksys-WAVE"
    Path(f"{stem}_channels.tsv").write_text(
        "name\tcomponent\ttype\ttracked_point\tunits\trole\n"
        "tt_x\tx\tPOS\tTT\tcm\tarticulator\ntt_y\ty\tPOS\tTT\tcm\tarticulator\n"
        "tt_z\tz\tPOS\tTT\tcm\tarticulator\nref_x\tx\tPOS\tREF\tcm\treference\n"
        "ref_y\ty\tPOS\tREF\tcm\treference\nref_z\tz\tPOS\tREF\tcm\treference\n"
        "acc\tx\tACCEL\tTT\tm/s^2\tn/a\n")
    Path(f"{stem}_motion.json").write_text('{"SamplingFrequency": 100, "TaskName": "talk"}')
    Path(f"{stem}_motion.tsv").write_text("1.5\t2\t-3\t0\t0\t0\t9.8\nn/a\tn/a\tn/a\t0.25\t0\t0\t9.8\n")
    with pytest.warns(UserWarning, match="channels left out .*: acc"):
        rec = read_recording(f"{stem}_motion.tsv")
    assert rec.layout.names == ["TT", "REF"] and rec.rate_hz == 100.0
    assert [c.role for c in rec.layout] == [ChannelRole.ARTICULATOR, ChannelRole.REFERENCE]
    assert rec.frames.positions[0, 0].tolist() == [15.0, 20.0, -30.0]
    assert np.isnan(rec.frames.positions[1, 0]).all() and rec.frames.positions[1, 1, 0] == 2.5


def test_the_install_script_pins_the_version_the_library_looks_for() -> None:
    script = (ROOT / "scripts" / "bids-validator.sh").read_text()
    assert re.search(r"^VERSION=(\S+)$", script, re.M).group(1) == VALIDATOR_VERSION  # type: ignore[union-attr]


@given(st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=50))
def test_float32_text_reads_back_to_the_same_bits(bits: list[int]) -> None:
    a = np.array(bits, np.uint32).view(np.float32)
    back = np.array([float("nan") if t == "n/a" else float(t) for t in format_floats(a)],
                    np.float64).astype(np.float32)  # fmt: skip
    nan = np.isnan(a)
    assert np.array_equal(np.isnan(back), nan)
    assert np.array_equal(back[~nan].view(np.uint32), a[~nan].view(np.uint32))


@given(st.lists(st.floats(allow_nan=False, width=64), min_size=1, max_size=50))
def test_float64_text_reads_back_to_the_same_bits(values: list[float]) -> None:
    a = np.array(values, np.float64)
    back = np.array([float(t) for t in format_floats(a)], np.float64)
    assert np.array_equal(back.view(np.uint64), a.view(np.uint64))


def test_labels_are_events_for_bids_tools(dataset: Path, sources: dict[str, Path],
                                          tmp_path: Path) -> None:  # fmt: skip
    from emacap.formats.bids import write_motion

    manifest = json.loads((sources["session"] / "session.json").read_text())
    events = sorted(dataset.rglob("sub-P01_*_events.tsv"))
    assert [e.name.replace("_events.tsv", "") for e in events] == [
        r.name.replace("_motion.tsv", "") for r in _runs(dataset)[:2]]  # tracksys, as BIDS asks
    rows = [line.split("\t") for line in events[0].read_text().splitlines()]
    assert rows == [["onset", "duration", "trial_type", "value"],
                    ["0.0", "0.6", "prompt", manifest["trials"][0]["prompt"]["text"]]]
    # words and phones, sorted by onset; tabs and line breaks of a label as one space
    rec = read_recording(sources["single"])
    rec.info = rec.info.replace(text="ba\tda\n", words=(Interval(0.3, 0.5, "da"), Interval(0.1, 0.3, "ba")),
                                phones=(Interval(0.1, 0.2, "b"),))  # fmt: skip
    out = tmp_path / "sub-01_task-reading_tracksys-EMA_motion.tsv"
    files = motion_files(out)
    assert {files["events.tsv"], files["events.json"]} <= set(write_motion(out, rec))
    rows = [line.split("\t") for line in files["events.tsv"].read_text().splitlines()[1:]]
    assert [r[2:] for r in rows] == [["prompt", "ba da"], ["word", "ba"], ["phone", "b"], ["word", "da"]]
    assert [float(r[0]) for r in rows] == [0.0, 0.1, 0.1, 0.3]
    assert read_motion(out).info.text == "ba\tda\n"  # emacap's own record keeps the label as it was
    # another tool's motion files (no _emacap.json): the labels from the events
    files["emacap.json"].unlink()
    files["audio.wav"].unlink()
    back = read_motion(out).info
    assert back.text == "ba da" and [w.label for w in back.words] == ["ba", "da"]
    assert back.phones == (Interval(0.1, 0.2, "b"),)
    # rewritten without labels: no stale events
    rec.info = rec.info.replace(text=None, words=(), phones=())
    write_motion(out, rec)
    assert not files["events.tsv"].exists() and not files["events.json"].exists()
    files["events.tsv"].write_text("onset\tduration\ttrial_type\nx\t1\tword\n")
    files["emacap.json"].unlink()
    with pytest.raises(FormatError, match=r"_events.tsv.*line 2: onset/duration is not a number"):
        read_motion(out)
