"""Haskins mview .mat: the real F01 recording, round trips, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from emacap.errors import FormatError
from emacap.formats import read_recording, write_recording
from emacap.formats.mview import read_mview, write_mview
from emacap.model import ChannelRole, SensorLayout
from emacap.recording_info import CoordinateFrame, Interval, MetadataLossWarning

MAT = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"


def test_reads_real_recording() -> None:
    rec = read_mview(MAT)
    assert rec.layout.names == ["TR", "TB", "TT", "UL", "LL", "ML", "JAW", "JAWL"]
    assert all(c.role is ChannelRole.ARTICULATOR for c in rec.layout)
    assert rec.rate_hz == 100.0 and len(rec.frames) == 262
    assert rec.audio is not None and rec.audio.shape == (114881, 1) and rec.audio_rate_hz == 44100
    assert rec.info.text == "The birch canoe slid on the smooth planks."
    assert rec.info.frame is CoordinateFrame.HEAD and rec.frame is CoordinateFrame.HEAD
    assert rec.info.provenance.sources == (str(MAT),)
    words = [w.label for w in rec.info.words]
    assert words == ["sp", "THE", "BIRCH", "CANOE", "SLID", "ON", "THE", "SMOOTH", "PLANKS", "sp"]
    assert len(rec.info.phones) == 29
    assert all(w.start_s <= w.end_s for w in rec.info.words)
    # Values exactly as stored: x y z → positions, angles 1-2 → angles, angle 3 → extra.
    raw = scipy.io.loadmat(MAT)["F01_B01_S01_R01_N"][0, 3]["SIGNAL"]  # TT
    np.testing.assert_array_equal(rec.frames.positions[:, 2], raw[:, :3])
    np.testing.assert_array_equal(rec.frames.angles[:, 2], raw[:, 3:5])
    np.testing.assert_array_equal(rec.frames.extra[:, 2], raw[:, 5])
    assert np.isnan(rec.frames.rms).all()
    # Plausible tongue-tip range for running speech, in mm.
    assert 5 < np.ptp(rec.frames.positions[:, 2, 2]) < 40


def test_round_trip_keeps_everything_but_rms(tmp_path: Path) -> None:
    rec = read_mview(MAT)
    write_mview(tmp_path / "copy.mat", rec)
    back = read_mview(tmp_path / "copy.mat")
    assert back.layout.names == rec.layout.names
    for f in ("positions", "angles", "extra"):
        np.testing.assert_array_equal(getattr(back.frames, f), getattr(rec.frames, f))
    np.testing.assert_array_equal(back.audio, rec.audio)
    for key in ("labels", "mview_source"):
        assert back.metadata[key] == rec.metadata[key]
    assert (back.info.text, back.info.words, back.info.phones, back.info.frame) == (
        rec.info.text, rec.info.words, rec.info.phones, rec.info.frame
    )
    assert back.metadata["mview_name"] == "copy"
    assert back.info.provenance.sources == (str(tmp_path / "copy.mat"), str(MAT))


def test_pos_to_mview_and_back(tmp_path: Path) -> None:
    src = read_recording(Path(__file__).parent / "data" / "ag50x" / "artk_ag501.pos")
    with pytest.warns(MetadataLossWarning, match=r"cannot hold rms \(the fit residual"):
        write_recording(tmp_path / "from_pos.mat", src)
    back = read_recording(tmp_path / "from_pos.mat")
    np.testing.assert_array_equal(back.frames.positions, src.frames.positions)
    np.testing.assert_array_equal(back.frames.angles, src.frames.angles)
    assert back.rate_hz == 250.0 and back.audio is None


def test_not_mview(tmp_path: Path) -> None:
    scipy.io.savemat(tmp_path / "other.mat", {"x": np.arange(3)})
    with pytest.raises(FormatError, match="no mview struct"):
        read_mview(tmp_path / "other.mat")
    (tmp_path / "junk.mat").write_bytes(b"MATLAB 5.0 MAT-file" + b"\x00" * 20)
    with pytest.raises(FormatError, match="junk.mat"):
        read_mview(tmp_path / "junk.mat")


def _small_mat(compress: bool = False) -> bytes:
    """``x = [0 1 2 3]`` as scipy writes it: matrix tag at 128, flags 136, dims 152,
    name 168 (small element), real part tag 176 (miDOUBLE, 32 bytes)."""
    import io
    import struct

    buf = io.BytesIO()
    scipy.io.savemat(buf, {"x": np.arange(4.0)}, do_compression=compress)
    blob = buf.getvalue()
    if not compress:
        assert struct.unpack_from("<II", blob, 176) == (9, 32)
    return blob


def _patch(blob: bytes, offset: int, value: int) -> bytes:
    import struct

    return blob[:offset] + struct.pack("<I", value) + blob[offset + 4 :]


@pytest.mark.parametrize(
    "make,offset,match",
    [
        # Type codes scipy indexes a table with unchecked: these crashed the interpreter.
        (lambda b: _patch(b, 176, 8), 176, "type 8 in a numeric matrix"),
        (lambda b: _patch(b, 176, 20752), 176, "numeric matrix"),
        (lambda b: _patch(b, 176, 14), 176, "numeric matrix"),
        (lambda b: _patch(b, 160, 0xFFFFFFFF), 152, "negative dimension"),
        (lambda b: _patch(b, 136, 7), 136, "flags"),
        (lambda b: _patch(b, 128, 3), 128, "expected a matrix"),
        (lambda b: _patch(b, 132, 4000), 128, "runs past the end"),
        (lambda b: b[:-3], 128, "runs past the end"),
        (lambda b: b[:100], 100, "128-byte"),
        (lambda b: b[:126] + b"XX" + b[128:], 126, "endian marker"),
    ],
)
def test_corrupt_mat_is_format_error_not_a_crash(
    tmp_path: Path, make: object, offset: int, match: str
) -> None:
    p = tmp_path / "bad.mat"
    p.write_bytes(make(_small_mat()))  # type: ignore[operator]
    with pytest.raises(FormatError, match=match) as ei:
        read_mview(p)
    assert ei.value.path == str(p) and ei.value.offset == offset


def test_corrupt_compressed_element_is_reported_at_its_tag(tmp_path: Path) -> None:
    blob = bytearray(_small_mat(compress=True))
    blob[140:150] = b"\xff" * 10  # inside the zlib stream that starts at 136
    p = tmp_path / "z.mat"
    p.write_bytes(bytes(blob))
    with pytest.raises(FormatError, match="corrupt MATLAB file") as ei:
        read_mview(p)
    assert ei.value.offset == 128
    assert read_mview(MAT).layout.n_channels == 8  # the sound file passes the check


def test_mat_to_pos_to_mat_keeps_names_sentence_and_words(tmp_path: Path) -> None:
    """Issue 8: .mat -> .pos -> .mat renamed TR...JAWL to Ch1...Ch8 and emptied SENTENCE, WORDS."""
    import warnings

    rec = read_recording(MAT)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MetadataLossWarning)  # V003 holds all of it
        write_recording(tmp_path / "t.pos", rec)
        mid = read_recording(tmp_path / "t.pos")
        write_recording(tmp_path / "back.mat", mid)
    back = read_recording(tmp_path / "back.mat")
    assert mid.layout == rec.layout and back.layout == rec.layout
    assert back.info.text == "The birch canoe slid on the smooth planks."
    assert back.info.words == rec.info.words and back.info.phones == rec.info.phones
    assert back.info.frame is CoordinateFrame.HEAD
    assert back.info.provenance.sources == (
        str(tmp_path / "back.mat"), str(tmp_path / "t.pos"), str(MAT)
    )
    np.testing.assert_array_equal(back.frames.positions, rec.frames.positions)


def test_description_survives_without_audio_and_in_another_frame(tmp_path: Path) -> None:
    src = read_recording(Path(__file__).parent / "data" / "ag50x" / "artk_ag501.pos")
    src.layout = SensorLayout.builtin("medina2022")
    src.info = src.info.replace(
        frame=CoordinateFrame.OCCLUSAL,
        text="päpä",
        words=(Interval(0.0, 0.02, "pä"),),
        calibration={"refs": [11, 12, 13]},
    ).with_step("head_correct", {"refs": [11, 12, 13]})
    with pytest.warns(MetadataLossWarning, match=r"cannot hold rms \(the fit residual"):
        write_recording(tmp_path / "o.mat", src)
    back = read_recording(tmp_path / "o.mat")
    assert back.audio is None
    assert back.layout == src.layout  # roles and descriptions, not mview's guesses
    assert back.info.frame is CoordinateFrame.OCCLUSAL
    assert back.info.text == "päpä" and back.info.words == src.info.words
    assert back.info.calibration == {"refs": [11, 12, 13]}
    assert [s.name for s in back.info.provenance.steps] == ["head_correct"]
