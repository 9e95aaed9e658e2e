"""EST track files: the artk ascii and binary vectors, round trips, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emacap.errors import FormatError
from emacap.formats.est import (
    EstTrack,
    read_est,
    read_est_recording,
    recording_to_track,
    track_to_recording,
    write_est,
)
from emacap.formats.pos import read_pos

DATA = Path(__file__).parent / "data"
AG500 = DATA / "ag50x" / "artk_ag500.pos"


@pytest.mark.parametrize("name", ["artk_esttrack.txt", "artk_esttrack.bin"])
def test_artk_tracks_hold_the_ag500_values(name: str) -> None:
    t = read_est(DATA / "est" / name)
    assert t.values.shape == (10, 84) and t.channel_names[:2] == ["Ch1_X", "Ch1_Y"]
    np.testing.assert_allclose(t.times, 0.005 * np.arange(1, 11), rtol=1e-6)
    assert not t.breaks.any()
    rec = track_to_recording(t)
    assert rec.rate_hz == 200.0 and rec.layout.names[-1] == "Ch12"
    np.testing.assert_array_equal(rec.frames.to_pos_array(), read_pos(AG500).data)


@pytest.mark.parametrize("binary,order", [(False, "01"), (True, "01"), (True, "10")])
def test_pos_to_est_round_trip(tmp_path: Path, binary: bool, order: str) -> None:
    rec = read_pos(AG500).to_recording()
    out = tmp_path / "t.est"
    write_est(out, recording_to_track(rec), binary=binary, byte_order=order)
    t = read_est(out)
    ref = read_est(DATA / "est" / "artk_esttrack.txt")
    np.testing.assert_array_equal(t.values, ref.values)
    np.testing.assert_allclose(t.times, ref.times, rtol=1e-6)
    assert t.channel_names == ref.channel_names
    assert read_est_recording(out).rate_hz == 200.0


def test_breaks_become_nan_and_back(tmp_path: Path) -> None:
    vals = np.arange(2 * 14, dtype=np.float32).reshape(2, 14)
    names = [
        f"{s}_{v}" for s in ("TT", "UL") for v in ("px", "py", "pz", "phi", "theta", "rms", "extra")
    ]
    t = EstTrack(np.array([0.0, 0.01]), vals, np.array([False, True]), names, {"EqualSpace": "1"})
    write_est(tmp_path / "b.est", t)
    rec = read_est_recording(tmp_path / "b.est")
    assert rec.layout.names == ["TT", "UL"] and rec.rate_hz == 100.0
    assert np.isnan(rec.frames.positions[1]).all() and not np.isnan(rec.frames.positions[0]).any()
    assert recording_to_track(rec).breaks.tolist() == [False, True]


def test_partial_channels_fill_nan(tmp_path: Path) -> None:
    t = EstTrack(
        np.arange(3) / 50, np.ones((3, 2), np.float32), np.zeros(3, bool), ["ui_x", "ui_y"]
    )
    rec = track_to_recording(t)
    assert rec.frames.positions.shape == (3, 1, 3) and np.isnan(rec.frames.positions[:, 0, 2]).all()
    with pytest.raises(FormatError, match="f0"):
        track_to_recording(EstTrack(t.times, t.values, t.breaks, ["f0", "energy"]))


def _cut(tmp_path: Path, blob: bytes) -> FormatError:
    p = tmp_path / "bad.est"
    p.write_bytes(blob)
    with pytest.raises(FormatError) as ei:
        read_est(p)
    assert ei.value.path == str(p) and ei.value.offset is not None
    return ei.value


def test_bad_input(tmp_path: Path) -> None:
    txt = (DATA / "est" / "artk_esttrack.txt").read_bytes()
    binary = (DATA / "est" / "artk_esttrack.bin").read_bytes()
    assert "wrong magic" in _cut(tmp_path, b"EST_File Wave\n" + txt[15:]).message
    assert "EST_Header_End" in _cut(tmp_path, txt[:500]).message
    e = _cut(tmp_path, binary[:-6])
    assert "binary data" in e.message and e.offset == len(binary) - 6
    e = _cut(tmp_path, txt.replace(b"NumFrames 10", b"NumFrames 11"))
    assert "NumFrames says 11" in e.message
    e = _cut(tmp_path, txt.replace(b" 17.000000 ", b" x17 "))
    assert "frame 0" in e.message and txt[e.offset : e.offset + 8] == b"0.005000"
    assert "ByteOrder" in _cut(tmp_path, binary.replace(b"ByteOrder 01", b"ByteOrder 99")).message
    assert (
        "whole number"
        in _cut(tmp_path, txt.replace(b"NumFrames 10", "NumFrames ²".encode("latin-1"))).message
    )
    assert (
        "can hold"
        in _cut(tmp_path, txt.replace(b"NumChannels 84", b"NumChannels 999999999999")).message
    )


_HEAD = (DATA / "est" / "artk_esttrack.txt").read_bytes()[:200]


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(
    prefix=st.sampled_from([b"", b"EST_File Track\n", _HEAD, _HEAD.replace(b"ascii", b"binary")]),
    body=st.binary(max_size=400),
)
def test_random_bytes_raise_only_format_error(tmp_path_factory, prefix: bytes, body: bytes) -> None:
    p = tmp_path_factory.mktemp("fuzz") / "f.est"
    p.write_bytes(prefix + body)
    try:
        track = read_est(p)
    except FormatError as e:
        assert e.path == str(p)
        return
    assert track.values.shape == (track.n_frames, len(track.channel_names))


@settings(max_examples=60, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(0, 6),
    c=st.integers(1, 5),
    binary=st.booleans(),
    order=st.sampled_from(["01", "10"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_write_read_round_trip(
    tmp_path_factory, n: int, c: int, binary: bool, order: str, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    values = rng.normal(0, 100, (n, c)).astype(np.float32)
    values[rng.random((n, c)) < 0.1] = np.nan
    track = EstTrack(
        np.round(np.arange(n) * 0.004 + 0.004, 6),
        values,
        rng.random(n) < 0.3,
        [f"S{i}_{'XYZ'[i % 3]}" for i in range(c)],
        {"EqualSpace": "1", "name": "x y"},
    )
    p = tmp_path_factory.mktemp("rt") / "t.est"
    write_est(p, track, binary=binary, byte_order=order)
    back = read_est(p)
    np.testing.assert_array_equal(back.values, track.values)  # NaN == NaN here
    np.testing.assert_array_equal(back.breaks, track.breaks)
    np.testing.assert_allclose(back.times, track.times, rtol=1e-6)
    assert back.channel_names == track.channel_names and back.fields["name"] == "x y"


def test_ascii_is_written_in_blocks_with_a_progress_hook(tmp_path: Path, monkeypatch) -> None:
    from emacap.formats import est

    monkeypatch.setattr(est, "ASCII_BLOCK", 3)  # 10 frames: blocks of 3, 3, 3, 1
    rng = np.random.default_rng(4)
    values = rng.normal(0, 50, (10, 4)).astype(np.float32)
    values[2, 1] = np.nan
    track = EstTrack(np.arange(10) * 0.004 + 0.004, values, np.arange(10) == 5, list("ABCD"), {})
    calls: list[int] = []

    def wrap(starts, total):
        calls.append(total)
        for s in starts:
            calls.append(s)
            yield s

    write_est(tmp_path / "b.est", track, wrap=wrap)
    assert calls == [4, 0, 3, 6, 9]
    back = read_est(tmp_path / "b.est")
    np.testing.assert_array_equal(back.values, values)
    np.testing.assert_array_equal(back.breaks, track.breaks)
    body = (tmp_path / "b.est").read_bytes().split(b"EST_Header_End\n")[1].decode()
    assert body.splitlines()[0] == "0.004000\t1 \t" + " ".join(f"{v:.9g}" for v in values[0])
