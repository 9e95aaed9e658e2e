"""replay:// opens Edinburgh Speech Tools tracks: artk's ascii and binary golden files, and
the same track written big-endian, play frame for frame as the AG500 .pos they came from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from emacap.devices import open_device
from emacap.formats.est import read_est, write_est
from emacap.formats.pos import read_pos
from emacap.model import FrameBlock

DATA = Path(__file__).parent / "data"


def _big_endian(tmp_path: Path) -> Path:
    out = tmp_path / "artk_be.est"
    write_est(out, read_est(DATA / "est" / "artk_esttrack.bin"), binary=True, byte_order="10")
    assert b"ByteOrder 10" in out.read_bytes()[:200]
    return out


@pytest.mark.parametrize("name", ["artk_esttrack.txt", "artk_esttrack.bin", "big-endian"])
def test_an_est_track_replays_as_the_pos_it_came_from(tmp_path: Path, name: str) -> None:
    path = _big_endian(tmp_path) if name == "big-endian" else DATA / "est" / name
    with open_device(f"replay://{path}?speed=max") as dev:
        assert (dev.info.n_channels, dev.info.rate_hz) == (12, 200.0)
        fb = FrameBlock.concat(list(dev))
    # artk wrote these tracks from artk_ag500.pos: the oracle is that file, not the EST reader
    expect = read_pos(DATA / "ag50x" / "artk_ag500.pos").data
    np.testing.assert_array_equal(fb.to_pos_array(), expect)
    np.testing.assert_array_equal(fb.seq, np.arange(len(expect)))
