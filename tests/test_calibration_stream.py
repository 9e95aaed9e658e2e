"""Head correction in blocks: the streamed trial equals the whole-trial correction;
the BLAS thread limit is held while it runs and restored, whatever the threads do."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from synthetic import REFS, synth
from threadpoolctl import threadpool_info

from emacap.calibration import FilterSettings, ReferencePose, occlusal_frame
from emacap.calibration.blas import one_blas_thread
from emacap.calibration.correction import plan_correction
from emacap.formats import read_pos
from emacap.model import FrameBlock, FrameFlag


def _trial_with_gaps(seconds: float = 60.0):
    """A moving trial with single dropouts, short and long holes in every sensor,
    and a reference lost for 0.4 s (frames that cannot be corrected)."""
    s = synth(seconds, head_deg=25, head_mm=25, noise_mm=0.1, seed=5)
    pos = s.recording.frames.positions
    n = len(pos)
    rng = np.random.default_rng(9)
    lost = rng.random((n, 16)) < 0.001  # single dropouts
    for c in range(16):
        for start in rng.integers(10, n - 200, 12):  # holes of 2-150 frames: bridged or split
            lost[start : start + int(rng.integers(2, 150)), c] = True
    lost[5000:5100, REFS[1]] = True  # a reference gone for 0.4 s: frames refused
    lost[[0, -1]] = False
    pos[lost] = np.nan
    return s.recording, ReferencePose(pos[20, REFS].astype(np.float64), tuple(REFS))


@pytest.mark.parametrize("channels", [None, [0, 4, 10, 11]])
def test_streamed_blocks_equal_the_whole_trial(channels) -> None:
    rec, pose = _trial_with_gaps()
    occl = occlusal_frame(np.array([10.0, 0, -8]), np.array([-20.0, 22, -6]),
                          np.array([-20.0, -22, -6]), ui=pose.positions[0])  # fmt: skip
    plan = plan_correction(rec, REFS, pose, occlusal=occl, channels=channels)
    n = len(rec.frames)
    assert plan.overlap > 100 and plan.calibration["head_invalid_frames"] > 0
    whole = next(iter(plan.blocks(n)))  # one block: the whole-trial filtering
    for size in (1000, 4999):  # blocks far shorter than the trial, cut anywhere
        streamed = FrameBlock.concat(plan.blocks(size))
        assert len(streamed) == n
        np.testing.assert_array_equal(np.isnan(streamed.positions), np.isnan(whole.positions))
        np.testing.assert_allclose(streamed.positions, whole.positions, rtol=0, atol=2e-4)
        np.testing.assert_array_equal(streamed.angles, whole.angles)
        np.testing.assert_array_equal(streamed.flags, whole.flags)
    flags = whole.flags
    invalid = (flags & np.uint16(FrameFlag.HEAD_INVALID)) != 0
    filled = (flags & np.uint16(FrameFlag.INTERPOLATED)) != 0
    assert invalid.sum() == plan.calibration["head_invalid_frames"]
    assert filled.sum() == plan.calibration["interpolated_frames"] > 0
    # a filled hole is finite; a long one stays NaN
    wanted = list(range(16)) if channels is None else channels
    assert np.isfinite(whole.positions[~invalid][:, wanted]).mean() > 0.9


def test_write_pos_streams_what_to_recording_holds(tmp_path) -> None:
    rec, pose = _trial_with_gaps(20.0)
    plan = plan_correction(rec, REFS, pose, filters=FilterSettings(15.0, 4.0))
    held = plan.to_recording()
    out = plan.write_pos(tmp_path / "out.pos", frames=777)
    back = read_pos(out).to_recording()
    np.testing.assert_array_equal(np.asarray(back.frames.positions), held.frames.positions)
    np.testing.assert_array_equal(np.asarray(back.frames.angles), held.frames.angles)
    assert back.info.calibration == held.info.calibration
    assert back.info.frame == held.info.frame
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


def _blas_threads() -> int:
    return max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")


@pytest.fixture
def two_blas_threads() -> None:
    """OpenBLAS's own default here: one thread per core (this machine has two)."""
    if _blas_threads() < 2:
        pytest.skip("BLAS runs on one thread in this process already")


def test_blocks_run_on_one_blas_thread_and_restore_it(two_blas_threads) -> None:
    rec, pose = _trial_with_gaps(20.0)  # 5000 frames: long enough for the block filter
    plan = plan_correction(rec, REFS, pose)
    seen = [_blas_threads() for _ in plan.blocks(600)]
    assert seen and set(seen) == {1}
    assert _blas_threads() >= 2


def test_the_limit_is_shared_between_threads(two_blas_threads) -> None:
    """Two threads entering and leaving out of order: one BLAS thread while either
    is inside, the original count once both have left, and the next caller from
    yet another thread is limited too."""
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()
    seen: dict[str, int] = {}

    def first() -> None:
        with one_blas_thread():
            a_in.set()
            b_in.wait(10)
            seen["both inside"] = _blas_threads()
        a_out.set()

    def second() -> None:
        a_in.wait(10)
        with one_blas_thread():
            b_in.set()
            a_out.wait(10)  # the first has left: the limit must still hold
            seen["after first left"] = _blas_threads()
        seen["both left"] = _blas_threads()

    def third() -> None:
        with one_blas_thread():
            seen["later, another thread"] = _blas_threads()

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    late = threading.Thread(target=third)
    late.start()
    late.join(20)
    assert seen["both inside"] == seen["after first left"] == 1, seen
    assert seen["later, another thread"] == 1, seen
    assert seen["both left"] >= 2 and _blas_threads() >= 2, seen


def test_a_forked_child_limits_on_its_own(two_blas_threads) -> None:
    """The control thread does not survive a fork: a child forked after (or while)
    the parent used the limit must still get it, not wait forever for that thread."""
    import multiprocessing

    with one_blas_thread():
        pass  # the control thread exists now
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(1) as pool:
        after = pool.apply_async(_threads_in_the_limit).get(timeout=60)
    with one_blas_thread(), ctx.Pool(1) as pool:  # forked inside the limit
        inside = pool.apply_async(_threads_in_the_limit).get(timeout=60)
    assert after == inside == 1


def _threads_in_the_limit() -> int:
    with one_blas_thread():
        return _blas_threads()
