"""Corpus export over simulated sessions: layout, determinism, loader, --check and the probe."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from emacap.cli.simulate import write_session
from emacap.errors import SessionError, UsageError
from emacap.export import Corpus, ExportSettings, check_corpus, export_corpus
from emacap.export.corpus import MEDINA2022_LANDMARKS
from emacap.formats.wav import read_wav, write_wav
from emacap.simulators import SimConfig

TRIALS, SECONDS = 10, 4.0


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("export")
    out = {}
    for name in ("aligned", "shifted"):
        out[name] = root / name
        write_session(out[name], SimConfig(seed=5), TRIALS, SECONDS)
    # The speech 100 ms late against the sync pulses (a delay in the microphone's path):
    # the stored sync model cannot see it, the probe must.
    for wav in sorted((out["shifted"] / "trials").glob("*.wav")):
        audio, rate = read_wav(wav)
        lag = round(0.1 * rate)
        audio[:, 0] = np.concatenate([np.zeros(lag, audio.dtype), audio[:-lag, 0]])
        write_wav(wav, audio, rate)
    return out


@pytest.fixture(scope="module")
def corpus(sessions: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("corpus") / "c"
    export_corpus([sessions["aligned"]], out, ExportSettings(group_by="trial"), workers=2)
    return out


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_as_documented(corpus: Path) -> None:
    info = json.loads((corpus / "corpus.json").read_text())
    assert info["version"] == 1 and info["units"] == "mm"
    assert info["landmarks"] == list(MEDINA2022_LANDMARKS)
    assert info["frame"]["name"] == "head" and info["samples_per_frame"] == 320
    lines = (corpus / "manifest.jsonl").read_text().splitlines()
    entries = [json.loads(line) for line in lines]
    assert len(entries) == TRIALS == info["counts"]["utterances"]
    for key in ("id", "subject", "session", "trial", "text", "rate", "duration_s", "n_frames",
                "n_audio", "split", "sync", "qa"):  # fmt: skip
        assert all(key in e for e in entries), key
    for e in entries:
        a, rate = sf.read(corpus / "audio" / f"{e['id']}.wav", dtype="int16")
        assert rate == 16000 and a.ndim == 1 and len(a) == e["n_audio"] == 320 * e["n_frames"]
        assert sf.info(corpus / "audio" / f"{e['id']}.wav").subtype == "PCM_16"
        ema = np.load(corpus / "ema" / f"{e['id']}.npy")
        assert ema.dtype == np.float32 and ema.shape == (e["n_frames"], 10, 3)
        # a 4 s trial at 250 Hz: frame starts 0 … 3.996 s lie in the EMA, 200 frames of
        # audio; the sync is the session's, by the pulses
        assert e["n_frames"] == 200 and e["sync"]["assumed"] is False
        assert e["sync"]["method"] == "pulses"
    train = (corpus / "train.lst").read_text().split()
    test = (corpus / "test.lst").read_text().split()
    assert sorted(train + test) == sorted(e["id"] for e in entries) and not set(train) & set(test)
    assert [e["id"] for e in entries if e["split"] == "train"] == train
    stats = json.loads((corpus / "stats.json").read_text())
    x = np.concatenate([np.load(corpus / "ema" / f"{i}.npy") for i in train]).astype(np.float64)
    np.testing.assert_allclose(stats["mean"], x.mean(axis=0), rtol=1e-9)
    np.testing.assert_allclose(stats["std"], x.std(axis=0), rtol=1e-9)


def test_rerun_and_pool_give_the_same_bytes(sessions: dict[str, Path], corpus: Path,
                                            tmp_path: Path) -> None:  # fmt: skip
    before = _tree(corpus)
    export_corpus([sessions["aligned"]], corpus, ExportSettings(group_by="trial"), workers=2)
    assert _tree(corpus) == before
    alone = tmp_path / "one-process"
    export_corpus([sessions["aligned"]], alone, ExportSettings(group_by="trial"), workers=1)
    assert _tree(alone) == before


def test_another_corpus_refused_unless_force(sessions: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "c"
    export_corpus([sessions["aligned"]], out, ExportSettings(group_by="trial"), workers=1)
    with pytest.raises(UsageError, match="out: .* holds a different corpus .*settings"):
        export_corpus([sessions["aligned"]], out, ExportSettings(seed=3), workers=1)
    (out / "audio" / "stale.wav").write_bytes(b"x")
    export_corpus([sessions["aligned"]], out, ExportSettings(frame_rate_hz=100.0), force=True,
                  workers=1)  # fmt: skip
    assert not (out / "audio" / "stale.wav").exists()
    assert Corpus(out).info["settings"]["frame_rate_hz"] == 100.0
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="no corpus.json"):
        export_corpus([sessions["aligned"]], other, workers=1)


def test_flat_shape_is_the_speech_driven_contract(sessions: dict[str, Path],
                                                  tmp_path: Path) -> None:  # fmt: skip
    """SpeechDrivenTongueAnimation, from its description: train.lst/test.lst in an index
    folder, <ema_dir>/<id>.npy of (n_frames, 30) landmark-major so reshape(-1, 10, 3) gives
    x, y, z per landmark in order; 16 kHz mono wavs read as int16, 50 fps features per id,
    truncated with the EMA to the shorter."""
    flat, full = tmp_path / "flat", tmp_path / "3d"
    export_corpus([sessions["aligned"]], flat, ExportSettings(ema_shape="flat"), workers=1)
    export_corpus([sessions["aligned"]], full, ExportSettings(), workers=1)
    ids = (flat / "train.lst").read_text().split() + (flat / "test.lst").read_text().split()
    assert len(ids) == TRIALS
    for uid in ids:
        ema = np.load(flat / "ema" / f"{uid}.npy")
        assert ema.ndim == 2 and ema.shape[1] == 30
        np.testing.assert_array_equal(ema.reshape(-1, 10, 3), np.load(full / "ema" / f"{uid}.npy"))
        audio, rate = sf.read(flat / "audio" / f"{uid}.wav", dtype="int16")
        assert rate == 16000 and audio.dtype == np.int16 and audio.ndim == 1
        n_feat = len(audio) // (16000 // 50)  # features at 50 fps
        assert min(n_feat, len(ema)) == len(ema) == n_feat  # nothing to truncate


def test_loader_windows_and_torch_message(corpus: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    c = Corpus(corpus)
    assert c.ids("train") == (corpus / "train.lst").read_text().split()
    pairs = list(c.windows("test", length=15, hop=5))
    n_test = len(c.ids("test"))
    assert len(pairs) == n_test * ((200 - 15) // 5 + 1)
    audio, ema = pairs[1]
    assert audio.shape == (15 * 320,) and ema.shape == (15, 10, 3)
    uid = c.ids("test")[0]
    np.testing.assert_array_equal(ema, c.ema(uid)[5:20])
    np.testing.assert_array_equal(audio, c.audio(uid)[5 * 320 : 20 * 320])
    monkeypatch.setitem(sys.modules, "torch", None)  # as without torch, even where it exists
    with pytest.raises(UsageError, match="PyTorch is not installed"):
        c.torch_dataset("train")


def test_check_and_probe_pass_on_a_simulated_corpus(corpus: Path) -> None:
    report = check_corpus(corpus, probe=True)
    assert report.ok, report.problems
    assert report.probe is not None and report.probe["peak_lag"] == 0
    assert report.probe["l2_mm"] < report.probe["l2_mean_mm"]


def test_probe_catches_audio_shifted_by_100_ms(sessions: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "shifted"
    export_corpus([sessions["shifted"]], out, ExportSettings(group_by="trial"), workers=1)
    report = check_corpus(out, probe=True)
    assert report.probe is not None and abs(report.probe["peak_lag"]) >= 4
    assert any("peaks at lag" in p for p in report.problems)


def test_check_finds_what_is_broken(corpus: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(corpus, bad)
    ids = Corpus(bad).ids()
    (bad / "audio" / f"{ids[0]}.wav").unlink()
    ema = np.load(bad / "ema" / f"{ids[1]}.npy")
    ema[3, 2, 1] = np.nan
    np.save(bad / "ema" / f"{ids[1]}.npy", ema)
    np.save(bad / "ema" / f"{ids[2]}.npy", ema[:-1])
    test = (bad / "test.lst").read_text().split()
    (bad / "train.lst").write_text((bad / "train.lst").read_text() + test[0] + "\n")
    stats = json.loads((bad / "stats.json").read_text())
    stats["mean"][0][0] += 0.5
    (bad / "stats.json").write_text(json.dumps(stats))
    problems = "\n".join(check_corpus(bad).problems)
    assert f"{ids[0]}: missing {ids[0]}.wav" in problems
    assert f"{ids[1]}: 1 frame(s) hold NaN" in problems
    assert f"{ids[2]}: ema float32 (199, 10, 3), expected float32 (200, 10, 3)" in problems
    assert "in both train.lst and test.lst" in problems
    assert "stats.json is not the mean and std of the train split" in problems
    assert check_corpus(corpus, allow_nan=True).ok


def test_session_without_ok_trials(sessions: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    s = tmp_path / "session"
    shutil.copytree(sessions["aligned"], s)
    manifest = json.loads((s / "session.json").read_text())
    for t in manifest["trials"]:
        t["status"] = "aborted"
    (s / "session.json").write_text(json.dumps(manifest))
    with pytest.raises(SessionError, match=r"no trial with status ok \(10 aborted\)"):
        export_corpus([s], tmp_path / "c")
    manifest["trials"][3]["status"] = "ok"
    (s / "session.json").write_text(json.dumps(manifest))
    report = export_corpus([s], tmp_path / "c", workers=1)
    assert report.exported == 1


def test_cli_export_and_check(sessions: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "c"
    run = [sys.executable, "-m", "emacap", "export"]
    r = subprocess.run(run + [str(sessions["aligned"]), "--out", str(out), "--json",
                              "--group-by", "trial"], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["exported"] == TRIALS
    r = subprocess.run(run + ["--check", str(out)], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stdout + r.stderr
    first = Corpus(out).ids()[0]
    (out / "ema" / f"{first}.npy").unlink()
    r = subprocess.run(run + ["--check", str(out)], capture_output=True, text=True)
    assert r.returncode == 1 and f"problem: {first}: missing {first}.npy" in r.stdout
    r = subprocess.run(run + [str(sessions["aligned"]), "--out", str(out), "--seed", "9"],
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2 and "--force replaces it" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run(run + [str(sessions["aligned"]), "--out", str(tmp_path / "x"),
                              "--landmarks", "TT,XY"], capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2 and "--landmarks: XY not in the layout" in r.stderr
    assert "it has TD, TB, BR" in r.stderr


def test_repetitions_of_a_prompt_share_a_split(sessions: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    s = tmp_path / "session"
    shutil.copytree(sessions["aligned"], s)
    manifest = json.loads((s / "session.json").read_text())
    prompts = ["The birch canoe.", "the BIRCH canoe", "Glue the sheet!", "glue the sheet",
               "A rod is used.", "a rod, is used", "Four hours.", "Four  hours", "Oak.", "oak"]
    for t, p in zip(manifest["trials"], prompts, strict=True):
        t["text"] = p
    (s / "session.json").write_text(json.dumps(manifest))
    out = tmp_path / "c"
    export_corpus([s], out, ExportSettings(seed=1), workers=1)
    entries = Corpus(out).manifest
    assert [e["text"] for e in entries] == prompts
    for a, b in zip(entries[::2], entries[1::2], strict=True):
        assert a["split"] == b["split"], (a["text"], b["text"])
    assert {e["split"] for e in entries} == {"train", "test"}
    assert check_corpus(out).ok
    # a repetition moved to the other split is leakage, and --check says so
    lines = (out / "manifest.jsonl").read_text().splitlines()
    first = json.loads(lines[0])
    first["split"] = "test" if first["split"] == "train" else "train"
    lines[0] = json.dumps(first)
    (out / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    assert any("is in both splits" in p for p in check_corpus(out).problems)
