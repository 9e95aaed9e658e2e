"""Live taps: put_* never blocks (a full queue drops and counts), a failing tap
harms nobody, close drains the queue."""

from __future__ import annotations

import threading

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from emacap.acquisition.taps import Tap, TapDrops
from emacap.model import AudioBlock, FrameBlock


def _frames(first: int, n: int, ch: int = 2) -> FrameBlock:
    d = np.full((n, ch, 7), float(first), np.float32)
    return FrameBlock.from_pos_array(d, first_seq=first)


def _audio(first: int, n: int) -> AudioBlock:
    return AudioBlock(first, np.zeros((n, 2), np.float32))


class Recorder(Tap):
    """Keeps what it is given; can be held inside its first block."""

    def __init__(self, max_blocks: int = 512, hold: bool = False) -> None:
        self.got: list[FrameBlock | AudioBlock] = []
        self.entered = threading.Event()
        self.release = threading.Event()
        if not hold:
            self.release.set()
        self.closed_in_worker = False
        super().__init__("recorder", max_blocks)

    def on_frames(self, block: FrameBlock) -> None:
        self.entered.set()
        self.release.wait()
        self.got.append(block)

    def on_audio(self, block: AudioBlock) -> None:
        self.got.append(block)

    def on_close(self) -> None:
        self.closed_in_worker = threading.current_thread() is self._thread


def _put_in_thread(fn) -> None:
    """Run the pipeline side in its own thread: if a put blocked, it would never end."""
    t = threading.Thread(target=fn, daemon=True)
    t.start()
    t.join(30)
    assert not t.is_alive(), "put_* blocked"


@settings(max_examples=15, deadline=None)
@given(max_blocks=st.integers(1, 6),
       sizes=st.lists(st.tuples(st.booleans(), st.integers(0, 50)), min_size=1, max_size=20))
def test_a_slow_tap_never_blocks_put_and_counts_what_it_drops(max_blocks, sizes):
    tap = Recorder(max_blocks, hold=True)
    first = _frames(0, 3)
    assert tap.put_frames(first)
    assert tap.entered.wait(10)  # the worker is inside its first block, held there
    blocks = [_frames(i, n) if is_frames else _audio(i, n) for i, (is_frames, n) in enumerate(sizes)]
    accepted: list[bool] = []

    def pipeline() -> None:
        for b in blocks:
            put = tap.put_frames if isinstance(b, FrameBlock) else tap.put_audio
            accepted.append(put(b))

    _put_in_thread(pipeline)
    assert accepted == [i < max_blocks for i in range(len(blocks))]
    lost = blocks[max_blocks:]
    lost_frames = [b for b in lost if isinstance(b, FrameBlock)]
    lost_audio = [b for b in lost if isinstance(b, AudioBlock)]
    assert tap.dropped == TapDrops(len(lost_frames), sum(len(b) for b in lost_frames),
                                   len(lost_audio), sum(len(b) for b in lost_audio))
    assert tap.dropped.any == bool(lost)
    tap.release.set()
    tap.close()
    assert tap.got == [first, *blocks[:max_blocks]]  # in order, each once, not copied
    assert tap.closed_in_worker


class Failing(Recorder):
    """Raises on every frame block whose first value is odd, and when closed."""

    def on_frames(self, block: FrameBlock) -> None:
        if int(block.seq[0]) % 2:
            raise RuntimeError(f"tap broke at {block.seq[0]}")
        self.got.append(block)

    def on_close(self) -> None:
        raise OSError("cannot release")


def test_a_tap_that_raises_does_not_stop_itself_or_the_others():
    bad, good = Failing(), Recorder()
    blocks = [_frames(i, 4) for i in range(10)]

    def pipeline() -> None:
        for b in blocks:
            for tap in (bad, good):
                assert tap.put_frames(b)
            for tap in (bad, good):
                assert tap.put_audio(_audio(4 * int(b.seq[0]), 4))

    _put_in_thread(pipeline)
    bad.close()  # its on_close raises: recorded, not raised
    good.close()
    assert [b.seq[0] for b in good.got if isinstance(b, FrameBlock)] == list(range(10))
    assert [b.seq[0] for b in bad.got if isinstance(b, FrameBlock)] == [0, 2, 4, 6, 8]
    assert sum(isinstance(b, AudioBlock) for b in bad.got) == 10  # kept going after errors
    assert bad.errors == 5 + 1 and isinstance(bad.last_error, OSError)
    assert good.errors == 0 and good.last_error is None
    assert bad.dropped == good.dropped == TapDrops()


def test_close_drains_the_queue_and_later_puts_are_counted_drops():
    tap = Recorder(hold=True)
    blocks = [_frames(i, 2) for i in range(50)]
    for b in blocks:
        assert tap.put_frames(b)
    tap.release.set()
    tap.close()
    assert tap.got == blocks and tap.pending == 0 and tap.closed
    assert not tap.put_frames(_frames(99, 7)) and not tap.put_audio(_audio(0, 100))
    assert tap.dropped == TapDrops(1, 7, 1, 100)
    tap.close()  # twice is harmless


class Batching(Tap):
    """Keeps what its hooks are given, batching over a wait that only close() ends."""

    def __init__(self) -> None:
        self.got: list[FrameBlock | AudioBlock] = []
        super().__init__("batching", 1000, batch_s=3600.0)

    def on_frames(self, block: FrameBlock) -> None:
        self.got.append(block)

    def on_audio(self, block: AudioBlock) -> None:
        self.got.append(block)


def test_a_batching_tap_joins_each_streams_blocks_in_order_where_they_follow_on():
    tap = Batching()
    frames = [_frames(5 * i, 5) for i in range(6)] + [_frames(40, 3)]  # a hole before 40
    frames += [_frames(43, 2, ch=3)]  # another channel count: a block of its own
    audio = [AudioBlock(480 * i, np.full((480, 2), i, np.float32), 48000.0, 0.01 * i, 7 + i)
             for i in range(5)]
    audio += [AudioBlock(2400 + 100, np.zeros((480, 2), np.float32)),  # samples lost before
              AudioBlock(2980, np.zeros((480, 2), np.float32), overflow=True),
              AudioBlock(3460, np.zeros((100, 2), np.float32))]

    def pipeline() -> None:
        for i, b in enumerate(frames):
            assert tap.put_frames(b)
            for a in audio[i:i + 1]:
                assert tap.put_audio(a)

    _put_in_thread(pipeline)
    tap.close()
    f = [b for b in tap.got if isinstance(b, FrameBlock)]
    a = [b for b in tap.got if isinstance(b, AudioBlock)]
    assert [b.seq.tolist() for b in f] == [[*range(30), 40, 41, 42], [43, 44]]
    np.testing.assert_array_equal(f[0].positions, FrameBlock.concat(frames[:7]).positions)
    assert [(b.first_sample, len(b), b.overflow) for b in a] == [
        (0, 2400, False), (2500, 480, False), (2980, 580, True)]
    np.testing.assert_array_equal(a[0].samples[:, 0], np.repeat(np.arange(5), 480))
    assert (a[0].adc_time, a[0].host_time_ns) == (0.0, 7)  # the stamps of its first block
    assert tap.pending == 0 and tap.dropped == TapDrops()
