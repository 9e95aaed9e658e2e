"""The live pipeline (emacap.acquisition.recorder) on the simulator: bounds, drops, pre-roll."""

from __future__ import annotations

import time

import numpy as np

from emacap.acquisition.device_audio import SimAudio
from emacap.acquisition.recorder import Recorder
from emacap.devices import open_device


class Sink:
    """A trial sink that keeps the seq it is given (and can be made slow)."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.seq: list[np.ndarray] = []
        self.audio: list[tuple[int, int, bool]] = []
        self.dropped: dict[str, int] = {}
        self.delay_s = delay_s

    def write_frames(self, block):
        self.seq.append(block.seq.copy())
        if self.delay_s:
            time.sleep(self.delay_s)

    def write_audio(self, block):
        self.audio.append((block.first_sample, len(block), bool(block.overflow)))

    def flush_if_due(self):
        pass

    def note_dropped(self, where, count):
        self.dropped[where] = self.dropped.get(where, 0) + count


def _run_until(rec, frames, timeout=60.0):
    deadline = time.monotonic() + timeout
    while rec.status().frames < frames:
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_a_long_fast_replay_stays_within_the_queue_and_ring_and_every_hole_is_a_counted_drop():
    with open_device("sim://?seed=1&realtime=0&block=25") as dev:
        rec = Recorder(dev, SimAudio(dev), preroll_s=0.1, postroll_s=0.0, queue_blocks=8)
        sink = Sink(delay_s=0.0005)  # slower than the simulator: the queue fills and drops
        with rec:
            rec.begin(sink)
            _run_until(rec, 60 * 250)  # a minute of data, as fast as it comes
            stats = rec.end(postroll=False)
        peak = dict(rec.peak)
    assert peak["queue_blocks"] <= 8
    # pre-roll, plus the block that pushes one out: at most a queue's worth of blocks
    # merged by the writer
    assert peak["ring_frames"] <= 25 + 8 * 25
    assert peak["ring_samples"] <= 4800 + 480
    seq = np.concatenate(sink.seq)
    assert np.all(np.diff(seq) > 0)
    holes = int(seq[-1] - seq[0] + 1 - len(seq))
    assert holes > 0, "the slow sink should have made the queue drop"
    # every frame missing inside the trial was dropped at the queue, and said so
    assert holes <= sink.dropped.get("queue_frames", 0) == stats.dropped["queue_frames"]


def test_a_trial_starts_with_the_pre_roll_and_ends_after_the_post_roll():
    with open_device("sim://?seed=2") as dev:
        rec = Recorder(dev, SimAudio(dev), preroll_s=0.3, postroll_s=0.3)
        sink = Sink()
        with rec:
            _run_until(rec, 200)
            read_at_begin = rec.status().frames
            rec.begin(sink)
            _run_until(rec, read_at_begin + 125)  # 0.5 s of frames, however long they take
            read_at_end = rec.status().frames
            stats = rec.end()
    seq = np.concatenate(sink.seq)
    assert np.all(np.diff(seq) == 1) and stats.events == []
    # the sim counts seq from 0: frame k is the (k+1)-th read
    assert abs(int(seq[0]) - (read_at_begin - 75)) <= 30  # 75 frames = 300 ms before begin
    assert int(seq[-1]) >= read_at_end - 1 + 75 - 30  # and 300 ms after end
    first, n, _ = sink.audio[0]
    last_first, last_n, _ = sink.audio[-1]
    audio_s = (last_first + last_n - first) / 48000
    assert abs(audio_s - len(seq) / 250) < 0.1


class OverflowingAudio(SimAudio):
    """Simulator audio that loses the blocks around sample ``at`` (an input overflow)."""

    def __init__(self, device, at):
        super().__init__(device)
        self.at = at

    def read(self, timeout=None):
        block = super().read(timeout)
        if block is not None and block.first_sample <= self.at < block.end_sample:
            block.overflow = True
        return block


def test_an_audio_overflow_is_a_trial_event_with_its_position():
    with open_device("sim://?seed=3") as dev:
        rec = Recorder(dev, OverflowingAudio(dev, at=48000 // 2 + 960), preroll_s=0.0)
        sink = Sink()
        with rec:
            rec.begin(sink)
            _run_until(rec, 250)
            stats = rec.end()
    flagged = [first for first, _, over in sink.audio if over]
    assert len(flagged) == 1
    assert stats.events == [f"audio overflow at sample {flagged[0]} ({flagged[0] / 48000:.3f} s): "
                            "samples before it were lost"]
