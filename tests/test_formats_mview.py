"""Haskins mview .mat: the real F01 recording, round trips, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from emacap.errors import FormatError
from emacap.formats import read_recording, write_recording
from emacap.formats.mview import read_mview, write_mview
from emacap.model import ChannelRole

MAT = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"


def test_reads_real_recording() -> None:
    rec = read_mview(MAT)
    assert rec.layout.names == ["TR", "TB", "TT", "UL", "LL", "ML", "JAW", "JAWL"]
    assert all(c.role is ChannelRole.ARTICULATOR for c in rec.layout)
    assert rec.rate_hz == 100.0 and len(rec.frames) == 262
    assert rec.audio is not None and rec.audio.shape == (114881, 1) and rec.audio_rate_hz == 44100
    assert rec.metadata["sentence"] == "The birch canoe slid on the smooth planks."
    assert rec.metadata["frame"] == "head"
    words = [w["label"] for w in rec.metadata["words"]]
    assert words == ["sp", "THE", "BIRCH", "CANOE", "SLID", "ON", "THE", "SMOOTH", "PLANKS", "sp"]
    assert len(rec.metadata["phones"]) == 29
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
    for key in ("sentence", "words", "phones", "labels", "mview_source"):
        assert back.metadata[key] == rec.metadata[key]
    assert back.metadata["mview_name"] == "copy"


def test_pos_to_mview_and_back(tmp_path: Path) -> None:
    src = read_recording(Path(__file__).parent / "data" / "ag50x" / "artk_ag501.pos")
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
