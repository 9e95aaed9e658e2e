"""AG501 .amp: our writer against hand-built bytes, calibration parsing, errors."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from emacap.errors import FormatError, UsageError
from emacap.formats.amp import read_amp, write_amp
from emacap.formats.pos import read_pos


def _hand_built(n_ch: int = 2, n: int = 3) -> tuple[bytes, np.ndarray, np.ndarray]:
    """An .amp file as the AG501 software lays it out (Praat's reader agrees)."""
    cal = np.arange(n_ch * 9, dtype=np.float64).reshape(n_ch, 9) / 8 + 0.5
    lines = b"NumberOfChannels=%d\nSamplingFrequencyHz=250\n" % n_ch
    for ch in range(n_ch):
        lines += b"Calf_Channel_%d=[ " % ch + b" ".join(b"%g" % v for v in cal[ch]) + b" ]\n"
    size = 15 + 9 + len(lines) + 2
    head = b"AG50xDATA_V003\n" + b"%08d\n" % size + lines + b"\x00\x1a"
    amps = np.arange(n * n_ch * 9, dtype=np.float32).reshape(n, n_ch, 9) - 7.25
    body = b"".join(struct.pack("<f", v) for v in amps.ravel())
    return head + body, amps, cal


def test_reads_hand_built_bytes(tmp_path: Path) -> None:
    blob, amps, cal = _hand_built()
    (tmp_path / "t.amp").write_bytes(blob)
    a = read_amp(tmp_path / "t.amp")
    assert a.header.version == "V003" and a.n_channels == 2 and a.rate_hz == 250.0
    assert a.data.shape == (3, 2, 9) and a.data.dtype == np.dtype("<f4")
    np.testing.assert_array_equal(a.data, amps)
    np.testing.assert_array_equal(a.calibration, cal)
    assert a.duration_s == pytest.approx(3 / 250)
    assert list(a.header.fields)[2:] == ["Calf_Channel_0", "Calf_Channel_1"]


def test_write_then_read_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    amps = rng.normal(size=(20, 16, 9)).astype(np.float32)
    cal = rng.uniform(0.9, 1.1, (16, 9))
    write_amp(tmp_path / "r.amp", amps, 250.0, cal, extra_fields={"Note": "x"})
    a = read_amp(tmp_path / "r.amp")
    np.testing.assert_array_equal(a.data, amps)
    np.testing.assert_array_equal(a.calibration, cal)  # repr() keeps every bit
    assert a.header.fields["Note"] == "x"


def test_writer_matches_hand_layout_apart_from_number_text(tmp_path: Path) -> None:
    blob, amps, cal = _hand_built()
    write_amp(tmp_path / "w.amp", amps, 250, cal)
    ours = (tmp_path / "w.amp").read_bytes()
    assert ours[-amps.nbytes :] == blob[-amps.nbytes :]
    assert ours.startswith(b"AG50xDATA_V003\n")


def test_pos_reader_refuses_amp(tmp_path: Path) -> None:
    blob, _, _ = _hand_built()
    (tmp_path / "t.pos").write_bytes(blob)
    with pytest.raises(FormatError, match="read_amp") as ei:
        read_pos(tmp_path / "t.pos")
    assert ei.value.offset == blob.find(b"Calf_Channel_0")


@pytest.mark.parametrize(
    "old,new,match",
    [
        (b"Calf_Channel_1=", b"Calf_Channel_7=", "no Calf_Channel_1"),
        (b"[ 0.5 ", b"[ 0.5 zz ", "expected"),
        (b" 1.5 ]", b" ]", "expected"),
    ],
)
def test_bad_calibration_lines(tmp_path: Path, old: bytes, new: bytes, match: str) -> None:
    blob, _, _ = _hand_built()
    head_len = int(blob[15:23])
    head = blob[:head_len].replace(old, new, 1)
    head = head[:15] + b"%08d" % len(head) + head[23:]
    p = tmp_path / "b.amp"
    p.write_bytes(head + blob[head_len:])
    with pytest.raises(FormatError, match=match) as ei:
        read_amp(p)
    assert ei.value.path == str(p) and ei.value.offset is not None


def test_amp_needs_header_and_partial_samples_fail(tmp_path: Path) -> None:
    (tmp_path / "v1.amp").write_bytes(np.zeros(9 * 12, "<f4").tobytes())
    with pytest.raises(FormatError, match="no AG50x header"):
        read_amp(tmp_path / "v1.amp")
    blob, _, _ = _hand_built()
    (tmp_path / "cut.amp").write_bytes(blob[:-4])
    with pytest.raises(FormatError, match="not a whole number"):
        read_amp(tmp_path / "cut.amp")
    with pytest.raises(UsageError, match="calibration"):
        write_amp(tmp_path / "x.amp", np.zeros((1, 2, 9)), 250, np.ones((3, 9)))
