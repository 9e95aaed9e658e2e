"""The NDI Wave TSV writer: every float32 position and quaternion reads back bit for bit
(six decimals, as the Wave writes, lose sensor positions below 16 mm), and
``emacap convert x.pos y.tsv`` keeps the positions and names what the export drops."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from emacap.cli.main import main
from emacap.formats.pos import read_pos
from emacap.formats.wave_tsv import read_wave_tsv, write_wave_tsv
from emacap.model import FrameBlock, Recording, SensorLayout
from emacap.protocols.rtc3d import quaternion_to_angles
from emacap.recording_info import MetadataLossWarning

DATA = Path(__file__).parent / "data"
_MM = st.floats(-2000, 2000, width=32, allow_subnormal=True)
_Q = st.floats(-1, 1, width=32, allow_subnormal=True)


@settings(max_examples=30, deadline=None)
@given(st.data())
def test_positions_and_quaternions_come_back_bit_for_bit(tmp_path_factory, data) -> None:
    n = data.draw(st.integers(1, 12))
    ch = data.draw(st.integers(1, 4))
    pos = data.draw(arrays(np.float32, (n, ch, 3), elements=_MM))
    q = data.draw(arrays(np.float32, (n, ch, 4), elements=_Q))
    lost = data.draw(arrays(bool, (n, ch)))
    pos[lost] = np.nan
    steps = data.draw(arrays(np.int64, n, elements=st.integers(1, 3)))
    seq = 100 + np.cumsum(steps)
    fb = FrameBlock(seq, seq * 4_000_000, np.zeros(n, np.int64), pos,
                    quaternion_to_angles(q), np.full((n, ch), np.nan), np.zeros(n, np.uint16))  # fmt: skip
    rec = Recording(SensorLayout.generic(ch), fb, 250.0, metadata={"ndi_wave": {"quaternions": q}})
    path = tmp_path_factory.mktemp("tsv") / "t.tsv"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Ch1..ChN, no rms, no extra: nothing is lost
        write_wave_tsv(path, rec)
    back = read_wave_tsv(path)
    at = seq - seq[0]  # skipped MeasIds come back as NaN frames at their own seq
    np.testing.assert_array_equal(back.frames.seq, np.arange(seq[0], seq[-1] + 1))
    np.testing.assert_array_equal(back.frames.device_time_ns[at], fb.device_time_ns)
    assert back.frames.positions[at].tobytes() == pos.tobytes()
    tracked = ~lost
    got_q = back.metadata["ndi_wave"]["quaternions"][at]
    assert got_q[tracked].tobytes() == q[tracked].tobytes()


def test_a_real_export_written_again_reads_the_same(tmp_path: Path) -> None:
    rec = read_wave_tsv(DATA / "ndi_wave" / "Example3.tsv")
    write_wave_tsv(tmp_path / "again.tsv", rec)
    again = read_wave_tsv(tmp_path / "again.tsv")
    write_wave_tsv(tmp_path / "twice.tsv", again)
    # the writer's own output is a fixed point, byte for byte
    assert (tmp_path / "twice.tsv").read_bytes() == (tmp_path / "again.tsv").read_bytes()
    assert again.frames.positions.tobytes() == rec.frames.positions.tobytes()


def test_convert_pos_to_tsv_keeps_positions_and_names_what_is_dropped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = DATA / "ag50x" / "artk_ag501.pos"
    out = tmp_path / "artk.tsv"
    assert main(["convert", str(src), str(out)]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "rms" in err and "the extra field" in err
    pos = read_pos(src)
    back = read_wave_tsv(out)
    assert back.rate_hz == pos.rate_hz and back.layout.n_channels == pos.n_channels
    assert back.frames.positions.tobytes() == np.ascontiguousarray(pos.data[:, :, :3]).tobytes()
    # angles travel as a quaternion of the sensor axis: the same direction, in float32
    phi, theta = np.radians(pos.data[:, :, 3]), np.radians(pos.data[:, :, 4])
    got = np.radians(back.frames.angles.astype(np.float64))
    axis = np.stack([np.cos(phi) * np.cos(theta), np.sin(phi) * np.cos(theta), np.sin(theta)])
    again = np.stack([np.cos(got[..., 0]) * np.cos(got[..., 1]),
                      np.sin(got[..., 0]) * np.cos(got[..., 1]), np.sin(got[..., 1])])  # fmt: skip
    np.testing.assert_allclose(again, axis, atol=1e-5)


def test_the_loss_warning_is_a_metadata_loss_warning(tmp_path: Path) -> None:
    rec = read_pos(DATA / "ag50x" / "artk_ag501.pos").to_recording()
    with pytest.warns(MetadataLossWarning, match="rms"):
        write_wave_tsv(tmp_path / "x.tsv", rec)
