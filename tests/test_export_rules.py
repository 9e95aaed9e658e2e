"""The export's rules from their text: frame timing, ties, n_frames, splits, bad input,
and the real Haskins recording exported exactly."""

from __future__ import annotations

import dataclasses
import json
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import resample_poly

import emacap
from emacap.errors import UsageError
from emacap.export import ExportFrameWarning, ExportSettings, export_corpus
from emacap.export.split import assign_splits, group_key, normalize_text
from emacap.export.timing import plan_frames
from emacap.simulators import SimConfig, simulate_trial

HASKINS = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"
HASKINS_NAMES = ("TR", "TB", "TT", "UL", "LL", "ML", "JAW", "JAWL")


@settings(max_examples=200, deadline=None)
@given(
    ema_rate=st.sampled_from([100, 200, 250, 400, 1000]),
    audio_rate=st.sampled_from([16000, 44100, 48000]),
    frame_rate=st.sampled_from([25, 50, 100]),
    n_ema=st.integers(2, 3000),
    offset=st.integers(-20000, 20000),
    n_audio=st.integers(1, 200000),
)
def test_n_frames_rule(ema_rate: int, audio_rate: int, frame_rate: int, n_ema: int,
                       offset: int, n_audio: int) -> None:  # fmt: skip
    """Frames whose start k/frame_rate lies within [first, last] EMA sample time and whose
    audio is complete, counted exactly (fractions); the audio is cut before the EMA."""
    spf = 16000 // frame_rate
    t0 = Fraction(offset, audio_rate)
    t1 = t0 + Fraction(n_ema - 1, ema_rate)
    n16 = n_audio * 16000 // audio_rate
    frames = [k for k in range(0, math.ceil(t1 * frame_rate) + 2)
              if t0 <= Fraction(k, frame_rate) <= t1 and (k + 1) * spf <= n16]  # fmt: skip
    plan = plan_frames(n16, 16000, frame_rate, float(t0), float(t1))
    assert plan.n_frames == len(frames)
    if frames:
        assert plan.first_frame == frames[0]
        assert plan.audio_slice == slice(frames[0] * spf, (frames[-1] + 1) * spf)


def _trial(path: Path, rate_hz: float = 250.0, seconds: float = 3.0,
           audio_s: float | None = None, seed: int = 2) -> emacap.model.Recording:  # fmt: skip
    rec, _ = simulate_trial(SimConfig(seed=seed, rate_hz=rate_hz), seconds)
    if audio_s is not None:
        n = int(audio_s * rec.audio_rate_hz)
        audio = rec.audio if n <= len(rec.audio) else np.pad(rec.audio, ((0, n - len(rec.audio)), (0, 0)))
        rec = dataclasses.replace(rec, audio=audio[:n])
    emacap.write_recording(path, rec)
    return rec


def test_nearest_ties_go_to_the_earlier_sample(tmp_path: Path) -> None:
    """At 100 Hz EMA and 40 frames/s, every odd frame starts halfway between two samples."""
    rec = _trial(tmp_path / "t.pos", rate_hz=100.0)
    with pytest.warns(ExportFrameWarning, match="device frame"):
        export_corpus([tmp_path / "t.pos"], tmp_path / "c", workers=1, settings=ExportSettings(
            frame_rate_hz=40.0, head_correct=False, train_fraction=1.0))  # fmt: skip
    ema = np.load(tmp_path / "c" / "ema" / "t.npy")
    names = [rec.layout.index(n) for n in ExportSettings().landmark_names]
    k = np.arange(len(ema))
    nearest = np.ceil(k * 100 / 40 - 0.5).astype(int)  # x.5 → the earlier sample
    np.testing.assert_array_equal(ema, rec.frames.positions[nearest][:, names].astype(np.float32))
    assert len(ema) == min(3 * 16000 // 400, int((len(rec.frames) - 1) / 100 * 40) + 1)


def test_haskins_recording_exported_exactly(tmp_path: Path) -> None:
    rec = emacap.read_recording(HASKINS)
    out = tmp_path / "c"
    export_corpus([HASKINS], out, workers=1, settings=ExportSettings(
        landmarks=HASKINS_NAMES, head_correct=False, train_fraction=1.0))  # fmt: skip
    entry = json.loads((out / "manifest.jsonl").read_text())
    # by the rule: 100 Hz EMA, 262 samples (last at 2.61 s): frames 0..130 start within it;
    # 114881 samples at 44.1 kHz are 41680 at 16 kHz: 130 whole frames of 320
    n16 = math.ceil(len(rec.audio) * 16000 / 44100)
    n_frames = min(n16 // 320, math.floor((len(rec.frames) - 1) / 100 * 50) + 1)
    assert n_frames == 130 and entry["n_frames"] == n_frames and entry["n_audio"] == 130 * 320
    assert entry["text"] == "The birch canoe slid on the smooth planks."
    assert entry["subject"] == "F01" and entry["rate"] == "normal" and entry["sync"]["assumed"]
    ema = np.load(out / "ema" / f"{entry['id']}.npy")
    # frame k starts at k/50 s: EMA sample 2k exactly, values as in the file
    np.testing.assert_array_equal(ema, rec.frames.positions[2 * np.arange(130)].astype(np.float32))
    audio, rate = sf.read(out / "audio" / f"{entry['id']}.wav", dtype="float32")
    assert rate == 16000 and sf.info(out / "audio" / f"{entry['id']}.wav").subtype == "PCM_16"
    want = resample_poly(rec.audio[:, 0].astype(np.float64), 160, 441)[: 130 * 320]
    np.testing.assert_allclose(audio, want, atol=1.0 / 32768 + 1e-6)
    info = json.loads((out / "corpus.json").read_text())
    assert info["frame"]["name"] == "head" and info["landmarks"] == list(HASKINS_NAMES)


def test_head_frame_source_refused_for_head_correction(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="already in the head frame; export it with head_correct=False"):
        export_corpus([HASKINS], tmp_path / "c", workers=1,
                      settings=ExportSettings(landmarks=HASKINS_NAMES))  # fmt: skip


def test_sources_in_different_frames_refused(tmp_path: Path) -> None:
    _trial(tmp_path / "t.pos")  # medina2022 names, device frame; the Haskins file: head frame
    # the first source's layout (Haskins) fixes the default landmarks: its articulators,
    # of which the medina2022 trial has no left lip corner (mview ML)
    with pytest.raises(UsageError, match="landmarks: ML not in the layout 'medina2022'"):
        export_corpus([HASKINS, tmp_path / "t.pos"], tmp_path / "c", workers=1,
                      settings=ExportSettings(head_correct=False))  # fmt: skip
    with pytest.raises(UsageError, match=r"different coordinate frames \(device: 1, head: 1\)"):
        export_corpus([HASKINS, tmp_path / "t.pos"], tmp_path / "d", workers=1,
                      settings=ExportSettings(landmarks=("TB", "TT", "UL", "LL"),
                                              head_correct=False))  # fmt: skip


def test_duration_mismatch_skipped_or_trimmed(tmp_path: Path) -> None:
    _trial(tmp_path / "long.pos", audio_s=4.5, seed=3)  # 3 s of EMA, 4.5 s of audio
    _trial(tmp_path / "short.pos", audio_s=2.5, seed=4)  # 0.5 s less audio: trimmed
    _trial(tmp_path / "same.pos", seed=5)
    report = export_corpus([tmp_path / n for n in ("long.pos", "short.pos", "same.pos")],
                           tmp_path / "c", workers=1)  # fmt: skip
    assert [s["id"] for s in report.skipped] == ["long"]
    assert "EMA lasts 3.000 s, audio 4.500 s: more than max_mismatch_s=1 apart" in report.skipped[0]["reason"]
    assert [n["id"] for n in report.notes] == ["short"] and "trimmed to 125 frames" in report.notes[0]["note"]
    entries = {json.loads(line)["id"]: json.loads(line)
               for line in (tmp_path / "c" / "manifest.jsonl").read_text().splitlines()}  # fmt: skip
    assert sorted(entries) == ["same", "short"]
    assert entries["short"]["n_frames"] == 125 and entries["same"]["n_frames"] == 150
    assert json.loads((tmp_path / "c" / "corpus.json").read_text())["skipped"][0]["id"] == "long"


def test_normalize_text() -> None:
    assert normalize_text("The birch canoe  slid, on the\tsmooth planks.") == \
        normalize_text("the BIRCH canoe slid on the smooth planks") == \
        "the birch canoe slid on the smooth planks"  # fmt: skip
    assert normalize_text("Ｔｈｅ “birch”—canoe") == "the birch canoe"


_PROMPTS = ["The birch canoe.", "the birch canoe", "Glue the sheet!", "glue  the SHEET",
            "A rod is used.", "", "Four hours", "four, hours?"]  # fmt: skip


@settings(max_examples=100, deadline=None)
@given(picks=st.lists(st.integers(0, len(_PROMPTS) - 1), min_size=1, max_size=40),
       fraction=st.floats(0.0, 1.0), seed=st.integers(0, 2**31), by=st.sampled_from(["text", "trial", "subject"]))  # fmt: skip
def test_splits_keep_groups_whole(picks: list[int], fraction: float, seed: int, by: str) -> None:
    entries = [{"id": f"u{i:03d}", "text": _PROMPTS[p], "subject": f"S{p % 3}"}
               for i, p in enumerate(picks)]  # fmt: skip
    split = assign_splits(entries, fraction, seed, by)
    assert split == assign_splits(list(reversed(entries)), fraction, seed, by)
    where: dict[str, set[str]] = {}
    for e in entries:
        where.setdefault(group_key(e, by), set()).add(split[e["id"]])
    assert all(len(s) == 1 for s in where.values())
    n_groups = len(where)
    values = set(split.values())
    if fraction == 0.0:
        assert values == {"test"}
    elif fraction == 1.0:
        assert values == {"train"}
    elif n_groups > 1:
        assert values == {"train", "test"}
    if by == "text":  # repetitions in other case and punctuation share a group
        texts = {normalize_text(e["text"]): split[e["id"]] for e in entries if e["text"]}
        for e in entries:
            if e["text"]:
                assert split[e["id"]] == texts[normalize_text(e["text"])]


def test_a_stored_sync_model_is_used(tmp_path: Path) -> None:
    """EMA that starts 100 ms into the audio: the fitted model (kept in the .pos) places
    it, the 5 frames of audio before it are cut, and frame 0 holds EMA sample 0."""
    rec, _ = simulate_trial(SimConfig(seed=6, clock_offset_s=0.1), 3.0)
    rec = emacap.synchronize(rec).attach_to(rec)
    emacap.write_recording(tmp_path / "t.pos", rec)
    out = tmp_path / "c"
    with pytest.warns(ExportFrameWarning):
        export_corpus([tmp_path / "t.pos"], out, workers=1, settings=ExportSettings(
            head_correct=False, train_fraction=1.0))  # fmt: skip
    entry = json.loads((out / "manifest.jsonl").read_text())
    assert entry["sync"]["assumed"] is False and entry["sync"]["method"] == "pulses"
    assert abs(entry["sync"]["offset_s"] - 0.1) < 1e-4
    assert entry["audio_start_s"] == 0.1
    ema = np.load(out / "ema" / "t.npy")
    names = [rec.layout.index(n) for n in ExportSettings().landmark_names]
    np.testing.assert_array_equal(ema, rec.frames.positions[5 * np.arange(len(ema))][:, names])
    # frames 5 … 154 start within the EMA (0.1 … 3.096 s); the 3 s of audio hold frames
    # 0 … 149 whole: frames 5 … 149
    assert len(ema) == min(int(3.0 * 50), int(3.096 * 50) + 1) - 5 == 145
    # head correction keeps the model
    export_corpus([tmp_path / "t.pos"], tmp_path / "hc", workers=1,
                  settings=ExportSettings(train_fraction=1.0))  # fmt: skip
    corrected = json.loads((tmp_path / "hc" / "manifest.jsonl").read_text())
    assert corrected["sync"] == entry["sync"] and corrected["n_frames"] == entry["n_frames"]


def test_progress_hook_sees_every_utterance(tmp_path: Path) -> None:
    for i in range(3):
        _trial(tmp_path / f"t{i}.pos", seconds=1.0, seed=10 + i)
    seen: list[tuple[int, int]] = []

    def bar(results, total):  # type: ignore[no-untyped-def]
        for n, r in enumerate(results, 1):
            seen.append((n, total))
            yield r

    export_corpus(sorted(tmp_path.glob("*.pos")), tmp_path / "c", workers=2, progress=bar)
    assert seen == [(1, 3), (2, 3), (3, 3)]


def test_linear_takes_the_point_between_samples(tmp_path: Path) -> None:
    rec = _trial(tmp_path / "t.pos", rate_hz=100.0)
    with pytest.warns(ExportFrameWarning):
        export_corpus([tmp_path / "t.pos"], tmp_path / "c", workers=1, settings=ExportSettings(
            frame_rate_hz=40.0, head_correct=False, ema_resample="linear", train_fraction=1.0))
    ema = np.load(tmp_path / "c" / "ema" / "t.npy")
    p = rec.frames.positions[:, [rec.layout.index(n) for n in ExportSettings().landmark_names]]
    t = np.arange(len(ema)) * 100 / 40  # frame starts in EMA samples: 0, 2.5, 5, 7.5, ...
    lo = np.floor(t).astype(int)
    hi = np.minimum(lo + 1, len(p) - 1)
    want = p[lo] + (t - lo)[:, None, None] * (p[hi] - p[lo])
    np.testing.assert_allclose(ema, want, atol=1e-4)
