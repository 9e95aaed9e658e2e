"""The one gap filler: lost frames become NaN frames at their own seq."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emacap.errors import UsageError
from emacap.gaps import GapFiller, fill_gaps
from emacap.model import FrameBlock, FrameFlag


def _block(seq: list[int], ch: int = 2) -> FrameBlock:
    n = len(seq)
    s = np.asarray(seq, np.int64)
    pos = np.repeat(s[:, None, None].astype(np.float32), ch, 1).repeat(3, 2)
    return FrameBlock(
        seq=s, device_time_ns=s * 4_000_000, host_time_ns=s + 7,
        positions=pos, angles=np.zeros((n, ch, 2)), rms=np.ones((n, ch)),
        flags=np.full(n, FrameFlag.SYNC, np.uint16),
    )


def test_a_hole_is_filled_at_its_seq_and_later_frames_do_not_move() -> None:
    out = fill_gaps(_block([0, 1, 2, 5, 6]))
    assert out.seq.tolist() == list(range(7))
    assert np.isnan(out.positions[3:5]).all() and np.isnan(out.rms[3:5]).all()
    assert out.positions[5, 0, 0] == 5 and out.positions[6, 0, 0] == 6
    assert out.device_time_ns.tolist() == [k * 4_000_000 for k in range(7)]
    assert out.host_time_ns[3] == 0 and out.host_time_ns[5] == 12
    assert out.flags[5] & FrameFlag.GAP_BEFORE and not out.flags[6] & FrameFlag.GAP_BEFORE
    assert out.flags[3] == 0  # the filled frames carry no device flags


def test_holes_between_blocks_and_before_the_first_expected_frame() -> None:
    g = GapFiller(expected_seq=0)
    a = g(_block([2, 3]))
    b = g(_block([6]))
    assert a.seq.tolist() == [0, 1, 2, 3] and b.seq.tolist() == [4, 5, 6]
    assert g.filled == 4
    # a hole between blocks advances in device time too (it stood still at the next
    # block's first frame, and the sync took each filled frame for a clock jump)
    assert b.device_time_ns.tolist() == [k * 4_000_000 for k in (4, 5, 6)]
    c = g(_block([9, 10]))
    assert c.device_time_ns.tolist() == [k * 4_000_000 for k in range(7, 11)]


def test_a_restart_is_kept_and_a_huge_jump_is_refused() -> None:
    out = fill_gaps(_block([10, 11, 0, 1]))
    assert out.seq.tolist() == [10, 11, 0, 1]
    with pytest.raises(UsageError, match="max_fill"):
        GapFiller(max_fill=100)(_block([0, 1000]))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(1, 5), min_size=1, max_size=40), st.integers(1, 7))
def test_delivered_frames_keep_their_values_and_seq_becomes_contiguous(steps, cut) -> None:
    seq = np.cumsum([0, *steps]).tolist()
    block = _block(seq)
    g = GapFiller()
    parts = [g(block[i : i + cut]) for i in range(0, len(block), cut)]
    out = FrameBlock.concat(parts)
    assert out.seq.tolist() == list(range(seq[0], seq[-1] + 1))
    kept = np.isin(out.seq, seq)
    np.testing.assert_array_equal(out.positions[kept], block.positions)
    assert np.isnan(out.positions[~kept]).all()
    assert g.filled == int((~kept).sum())
