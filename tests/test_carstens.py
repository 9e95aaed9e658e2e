"""A Carstens AG501 folder (NNNN.pos + the device's own mono NNNN.wav, no session.json):
header keys kept, device-locked sync, and info / qa / view / sync check / export of it."""

from __future__ import annotations

import json
import warnings
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from carstens import LAB_CHANNELS, UNPLUGGED, lab_layout, write_carstens_folder, write_lab_layout
from hypothesis import given, settings
from hypothesis import strategies as st
from synthetic import AUDIO_RATE, RATE, make_trial

from emacap.cli.main import main
from emacap.formats import read_pos, read_recording, write_pos, write_wav
from emacap.formats.carstens import carstens_folder, is_carstens_folder
from emacap.formats.pos import device_header
from emacap.recording_info import MetadataLossWarning
from emacap.sync import ClockModel, synchronize_recording
from emacap.sync.device import LENGTH_TOLERANCE_FRAMES, MIN_COVERAGE, device_sync, skip_reason

CLICKS = (100, 455, 800)  # frames whose audio sample k*192 holds a click


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, object]:
    """Four trials: 0002 at 44.1 kHz, 0003 covering 500 of 896 frames; the lab layout beside."""
    root = tmp_path_factory.mktemp("carstens")
    folder = write_carstens_folder(root / "lab", n_trials=4, clicks=CLICKS, speech=False,
                                   overrides={2: {"audio_rate": 44100},
                                              3: {"audio_frames": 500}})  # fmt: skip
    return folder.path, write_lab_layout(root / "lab.toml"), folder


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# --- the fixture is what the lab's AG501 writes -----------------------------------------


def test_fixture_files_are_as_the_ag501_writes_them(lab) -> None:
    path, _, truth = lab
    assert not (path / "session.json").exists() and is_carstens_folder(path)
    t = truth.trials[0]
    assert t.audio_samples == 896 * 192 + 6
    pos = read_pos(t.pos)
    assert pos.header.version == "V003" and "ChannelNames" not in pos.header.fields
    data = np.asarray(pos.data)
    assert not data[:, [c - 1 for c in UNPLUGGED], :6].any()  # unplugged: exact zeros
    assert truth.channels == LAB_CHANNELS and lab_layout().names == list(LAB_CHANNELS.values())


# --- header keys ---------------------------------------------------------------------

_KEY = st.from_regex(r"[a-z]{3,10}\.[A-Za-z_]{1,20}", fullmatch=True)
_VALUE = st.text(st.characters(min_codepoint=32, max_codepoint=126, exclude_characters="="),
                 max_size=30)  # fmt: skip


@settings(max_examples=40, deadline=None)
@given(fields=st.dictionaries(_KEY, _VALUE, min_size=1, max_size=6))
def test_foreign_header_lines_become_the_pos_header_step(tmp_path_factory, fields) -> None:
    p = tmp_path_factory.mktemp("h") / "x.pos"
    write_pos(p, np.zeros((3, 2, 7), np.float32), 250.0, version="V003", extra_fields=fields)
    pos = read_pos(p)
    assert device_header(pos.info) == fields
    assert {k: pos.header.fields[k] for k in fields} == fields


def test_header_keys_through_info_convert_and_export(lab, tmp_path, capsys) -> None:
    path, layout, truth = lab
    header = truth.trials[0].header
    rc, out, _ = _run(capsys, "info", "--json", str(path / "0001.pos"))
    rep = json.loads(out)
    assert rc == 0 and {k: rep["header"][k] for k in header} == header
    assert device_header(read_pos(path / "0001.pos").info) == header
    for ext in ("pos", "mat", "est"):  # formats that keep provenance keep the lines
        out_file = tmp_path / f"c.{ext}"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MetadataLossWarning)
            assert main(["convert", str(path / "0001.pos"), str(out_file)]) == 0
        assert device_header(read_recording(out_file).info) == header, ext
    assert read_pos(tmp_path / "c.pos").header.fields["normpos.Taxonomic_Distance_Mean"] == \
        header["normpos.Taxonomic_Distance_Mean"]  # fmt: skip
    capsys.readouterr()
    rc, _, err = _run(capsys, "convert", str(path / "0001.pos"), str(tmp_path / "c.tsv"))
    assert rc == 0 and "cannot hold provenance steps (pos_header)" in err  # one loss warning


# --- device-locked sync ----------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 5000), extra=st.integers(-400, 400))
def test_device_sync_arithmetic(n: int, extra: int) -> None:
    samples = max(n * 192 + extra, 0)
    r = device_sync(n, 250.0, 48000.0, samples)
    assert r.model.method == "device" and r.model.segments[0].ratio == 192.0
    assert r.model.position(np.array([0, n - 1])).tolist() == [0.0, (n - 1) * 192.0]
    q = r.quality
    assert q.length_mismatch_samples == samples - n * 192
    assert q.trailing_samples == max(samples - n * 192, 0)
    short = samples < MIN_COVERAGE * n * 192
    assert ("audio-too-short" in q.flags) == short
    off = abs(samples - n * 192) > LENGTH_TOLERANCE_FRAMES * 192
    assert ("audio-length-mismatch" in q.flags) == (off and not short)
    assert (skip_reason(r) is not None) == short


def test_device_locked_constructor() -> None:
    m = ClockModel.device_locked(250.0, 48000.0, seq_start=10)
    assert m.method == "device" and m.position(np.array([10, 11]))[1] == 192.0
    assert ClockModel.from_dict(m.to_dict(), "t") == m


def test_sync_check_on_mono_device_audio(lab, capsys) -> None:
    path, layout, _ = lab
    pos, wav = str(path / "0001.pos"), str(path / "0001.wav")
    rc, out, _ = _run(capsys, "sync", "check", "--pos", pos, "--wav", wav, "--layout", str(layout))
    assert rc == 0 and "sync by device" in out
    assert "mono audio beside an AG501 .pos: device-locked, 192 samples per frame" in out
    rc, out, _ = _run(capsys, "sync", "check", "--json", "--pos", pos, "--wav", wav)
    d = json.loads(out)
    seg = d["model"]["segments"][0]
    assert seg["offset_samples"] == 0.0 and seg["ratio"] == 192.0
    assert d["quality"]["trailing_samples"] == 6 and d["quality"]["flags"] == ["sync: device"]
    rc, out, err = _run(capsys, "sync", "check", "--pos", pos, "--wav", wav, "--sync-channel", "2")
    assert rc == 2 and out == "" and err.count("\n") == 1
    assert "--sync-channel 2: the audio is mono" in err and "device-locked" in err


@pytest.mark.parametrize("trial, flag", [("0002", "audio-rate"), ("0003", "audio-too-short")])
def test_sync_check_flags_audio_that_is_not_the_devices(lab, capsys, trial, flag) -> None:
    path, _, _ = lab
    args = ["sync", "check", "--pos", str(path / f"{trial}.pos"), "--wav", str(path / f"{trial}.wav")]
    rc, out, _ = _run(capsys, *args)
    assert rc == 0 and flag in out
    rc, _, _ = _run(capsys, *args, "--strict")
    assert rc == 1


def test_sync_check_with_a_pulse_channel_still_fits_pulses(tmp_path, capsys) -> None:
    tr = make_trial(6.0, offset_s=0.2)
    pos, wav = tmp_path / "p.pos", tmp_path / "p.wav"
    write_pos(pos, tr.frames, RATE, version="V003")
    write_wav(wav, tr.audio, AUDIO_RATE, subtype="PCM_24")
    rc, out, _ = _run(capsys, "sync", "check", "--pos", str(pos), "--wav", str(wav))
    assert rc == 0 and "sync by pulses" in out and "0.2000" in out
    rc, out, _ = _run(capsys, "sync", "check", "--pos", str(pos), "--wav", str(wav),
                      "--sync-channel", "2")  # fmt: skip
    assert rc == 0 and "sync by pulses" in out


def test_synchronize_recording_chooses_the_device(lab) -> None:
    path, layout, _ = lab
    rec = read_recording(path / "0001.pos", layout=layout)
    r = synchronize_recording(rec)
    assert r.quality.method == "device" and r.quality.trailing_samples == 6


# --- the folder as a source ---------------------------------------------------------------


def test_carstens_folder_lists_from_headers(lab) -> None:
    path, _, _ = lab
    trials = carstens_folder(path)
    assert [t.stem for t in trials] == ["0001", "0002", "0003", "0004"]
    assert trials[0].n_frames == 896 and trials[0].audio_samples == 172038
    assert trials[1].audio_rate_hz == 44100.0


def test_info_lists_frames_samples_and_device_sync(lab, capsys) -> None:
    path, layout, _ = lab
    rc, out, _ = _run(capsys, "info", str(path), "--layout", str(layout))
    assert rc == 0
    line = next(ln for ln in out.splitlines() if ln.startswith("0001"))
    assert " 896 " in line and "172038" in line and line.rstrip().endswith("device +6")
    assert "audio-rate" in next(ln for ln in out.splitlines() if ln.startswith("0002"))
    rc, out, _ = _run(capsys, "info", "--json", str(path), "--layout", str(layout))
    t = json.loads(out)["trials"][0]
    assert t["sync"] == "device" and t["trailing_samples"] == 6 and t["layout"] == "lab_ag501"


def test_qa_of_the_folder_with_the_lab_layout(lab, capsys) -> None:
    path, layout, _ = lab
    rc, out, _ = _run(capsys, "qa", "--json", str(path), "--layout", str(layout))
    reps = json.loads(out)
    assert rc == 0 and len(reps) == 4
    assert "RM" in json.dumps(reps[0]) and "NOSE" in json.dumps(reps[0])


def test_view_source_of_the_folder(lab) -> None:
    from emacap.viewer.sources import open_source

    path, layout, _ = lab
    src = open_source(path, reader=partial(read_recording, layout=layout))
    assert [t.name for t in src.trials] == ["0001", "0002", "0003", "0004"]
    assert "device, 6 trailing samples" in src.trials[0].summary()
    rec = src.trials[0].load()
    assert rec.info.sync is not None and rec.info.sync["model"]["method"] == "device"
    assert rec.layout.names[:3] == ["RM", "LM", "NOSE"]


def test_export_uses_the_device_clock_and_skips_foreign_audio(lab, tmp_path, capsys) -> None:
    path, layout, truth = lab
    out = tmp_path / "corpus"
    rc, text, _ = _run(capsys, "export", str(path), "--out", str(out), "--layout", str(layout),
                       "--landmarks", "TT,TB,TD,UL,LL,JAW", "--no-headcorrect",
                       "--workers", "1")  # fmt: skip
    assert rc == 0
    assert "skipped lab_0002" in text and "audio-rate" in text
    assert "skipped lab_0003" in text and "audio-too-short" in text
    entries = [json.loads(ln) for ln in (out / "manifest.jsonl").read_text().splitlines()]
    assert [e["id"] for e in entries] == ["lab_0001", "lab_0004"]
    e = entries[0]
    assert e["sync"]["method"] == "device" and not e["sync"]["assumed"]
    assert e["sync"]["trailing_samples"] == 6
    assert e["source_header"] == truth.trials[0].header  # provenance: the Carstens lines
    # alignment: the click of frame k is at corpus time k/250 s; corpus frame k/5's EMA
    # is source frame k (nearest, at the frame's start)
    import soundfile as sf

    audio, rate = sf.read(out / "audio" / "lab_0001.wav")
    ema = np.load(out / "ema" / "lab_0001.npy")
    src = np.asarray(read_pos(path / "0001.pos").data)[:, [3, 4, 5, 6, 7, 8], :3]
    for k in CLICKS:
        at = k / RATE * rate
        lo, hi = int(at) - 40, int(at) + 40
        assert abs(lo + int(np.argmax(audio[lo:hi])) - at) <= 1, k
        if k % 5 == 0:
            np.testing.assert_allclose(ema[k // 5], src[k], atol=1e-4)


def test_export_head_corrects_from_the_first_trials_references(lab, tmp_path, capsys) -> None:
    path, layout, _ = lab
    rc, _, _ = _run(capsys, "export", str(path), "--out", str(tmp_path / "c"), "--layout",
                    str(layout), "--landmarks", "TT,JAW", "--workers", "1")  # fmt: skip
    assert rc == 0
    meta = json.loads((tmp_path / "c" / "corpus.json").read_text())
    assert meta["frame"]["name"] == "head" and meta["counts"]["utterances"] == 2
