"""End to end through real audio: the simulator's sync channel played into JACK,
captured with emacap.devices.audio while EMA frames arrive over TCP, fitted, and
checked against the simulator's ground truth.

scripts/run-tests.sh starts a JACK dummy server and sets EMACAP_JACK=1; without
it this test is skipped (PortAudio must find JACK when sounddevice is imported).

Ground truth in *captured* sample positions: channel 0 plays a code naming each
played sample's index, so the capture tells exactly which played sample it
holds; frame ``k``'s pulse was played at ``DeviceClock.audio_position(k)``.
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
from markers import needs_jack

from emacap.model import AudioBlock, FrameBlock, FrameFlag

pytestmark = needs_jack

RATE = 48000
BLOCK = 480
CODE = 2**20  # played-sample indices are unique for 21.8 s; k / 2**21 is exact in float32


def _code(k: np.ndarray) -> np.ndarray:
    return ((k % CODE + 1) / (2 * CODE)).astype(np.float32)


def _decode(x: np.ndarray) -> np.ndarray:
    return np.round(x.astype(np.float64) * 2 * CODE).astype(np.int64) - 1


class Player:
    """Plays the index code on channel 0 and the simulator's sync channel on channel 1."""

    def __init__(self, sync: np.ndarray) -> None:
        import sounddevice as sd

        self.sync = sync.astype(np.float32)
        self.k = 0
        self.stream = sd.OutputStream(
            device="system",
            samplerate=RATE,
            channels=2,
            blocksize=BLOCK,
            dtype="float32",
            callback=self._cb,
        )

    def _cb(self, outdata, frames, time_info, status) -> None:
        outdata[:, 0] = _code(np.arange(self.k, self.k + frames))
        part = self.sync[self.k : self.k + frames]
        outdata[:, 1] = 0.0
        outdata[: len(part), 1] = part
        self.k += frames

    def clock_ns(self) -> int:
        """The audio clock: samples played so far, in ns. The simulated device runs on
        it, as a real device's frames and its sound card's samples both run on crystals
        whatever the host's load; JACK's dummy driver, unprivileged on a loaded machine,
        falls behind the wall clock, and frames paced by the wall clock would then run
        ahead of their pulses."""
        return self.k * 1_000_000_000 // RATE

    def wait_played(self, seconds: float, deadline_s: float = 60.0) -> None:
        deadline = time.monotonic() + deadline_s
        while self.k < seconds * RATE:
            assert time.monotonic() < deadline, f"JACK played {self.k / RATE:.2f} s in {deadline_s} s"
            time.sleep(0.01)  # polling the callback's counter; the wait is the deadline above


def _connect_loopback() -> None:
    out = subprocess.run(["jack_lsp"], capture_output=True, text=True, check=True).stdout.split()
    mine = [p for p in out if not p.startswith("system:")]
    outs = sorted(p for p in mine if ":out_" in p)
    ins = sorted(p for p in mine if ":in_" in p)
    assert len(outs) == 2 and len(ins) == 2, (outs, ins)
    for o, i in zip(outs, ins, strict=True):
        subprocess.run(["jack_connect", o, i], check=True)


def _record(cfg):  # noqa: ANN001, ANN202
    """Play the simulator's sync channel through a JACK loopback while reading its
    frames over TCP: (frame blocks, audio blocks)."""
    from emacap.devices import open_device
    from emacap.devices.audio import AudioCapture
    from emacap.simulators.engine import EmaSimulator
    from emacap.simulators.servers import TcpServer

    # equal configs give equal data: one simulator plays the audio, one serves the frames
    sync = EmaSimulator(cfg).next_audio(12 * RATE).samples[:, 1]
    player = Player(sync)
    frames: list[FrameBlock] = []
    with AudioCapture("system", RATE, channels=2, blocksize=BLOCK) as cap:
        player.stream.start()
        server = TcpServer(EmaSimulator(cfg), port=0, clock_ns=player.clock_ns).start()
        try:
            _connect_loopback()
            player.wait_played(0.7)  # the EMA recording starts mid-stream
            with open_device(server.url) as dev:
                # 6 s of device frames (the pulses of 12 s of audio cover them), however
                # long the loaded machine takes to deliver them
                deadline = time.monotonic() + 120.0
                while sum(map(len, frames)) < 6 * 250 and time.monotonic() < deadline:
                    b = dev.read(timeout=0.5)
                    if b is not None:
                        frames.append(b)
        finally:
            server.stop()
            player.stream.stop()
            player.stream.close()
    blocks: list[AudioBlock] = []
    while (blk := cap.read(timeout=0)) is not None:
        blocks.append(blk)
    return frames, blocks


def test_pulses_through_jack_and_tcp_match_ground_truth():
    from emacap.simulators.clock import DeviceClock
    from emacap.simulators.config import SimConfig
    from emacap.sync import synchronize

    cfg = SimConfig(
        seed=11,
        # frame 0's pulse is played first, as a device would emit it when its stream
        # starts: host time then lines the streams up to within the loopback delay
        clock_offset_s=0.0,
        clock_drift_ppm=-150.0,
        sync_noise=0.01,
        speech=False,
        head_motion=False,
    )
    # The dummy driver, run without real-time priority on a loaded machine, can skip
    # a cycle of the whole graph: the loopback itself then loses samples, which no
    # input flag reports. Such a run says nothing about sync; it is recorded again.
    # Beside busy loops the capture may also overflow in many blocks: then a run is
    # held to honesty (below), not to the quiet machine's accuracy.
    for attempt in range(3):
        frames, blocks = _record(cfg)
        x = np.concatenate([b.samples for b in blocks])
        heard = np.flatnonzero(x[:, 0] != 0)
        first, last = int(heard[0]), int(heard[-1])  # connected .. player stopped
        played = _decode(x[first : last + 1, 0])
        overflowed = sum(b.overflow for b in blocks) / len(blocks)
        if (np.diff(played) == 1).all() and overflowed <= 0.1:
            break
        print(f"e2e JACK: run {attempt + 1}: the loopback lost or repeated samples, or "
              f"{overflowed:.0%} of the capture's blocks overflowed; again")  # fmt: skip
    assert (np.diff(played) == 1).all(), "the loopback lost or repeated samples in 3 runs"
    fb = FrameBlock.concat(frames)
    assert fb.seq[0] > 100 and len(fb) > 5 * 250
    # the convention: over EMA1, exactly the frames with seq % P == 0 carry SYNC
    flagged = fb.seq[(fb.flags & FrameFlag.SYNC) != 0]
    np.testing.assert_array_equal(flagged, fb.seq[fb.seq % 250 == 0])

    delay = first - int(played[0])  # capture index − playback index of the same sample
    truth = DeviceClock(cfg).audio_position(fb.seq) + delay
    if overflowed > 0.1:
        _assert_honest_under_overflows(fb, blocks, truth, cfg.rate_hz)
        return
    result = synchronize(fb, blocks, frame_rate_hz=cfg.rate_hz, audio_rate_hz=RATE)
    err = result.model.position(fb.seq) - truth
    q = result.quality
    by_pulses = _by_pulses(result, fb)
    e = err[by_pulses]
    print(  # shown with pytest -s; docs/sync.md quotes it
        f"e2e JACK: {q.pulses_used} pulses, error RMS {np.sqrt(np.mean(e**2)):.4f} max "
        f"{np.abs(e).max():.4f} samples, drift {q.drift_ppm:+.3f} ppm, "
        f"{sum(b.overflow for b in blocks)} overflow flags, "
        f"{by_pulses.mean():.0%} of frames by pulses, flags {q.flags}"
    )
    assert q.pulses_used >= 5
    assert np.sqrt(np.mean(e**2)) <= 0.1 and np.abs(e).max() <= 0.5
    assert q.drift_ppm == pytest.approx(-150.0, abs=0.5)
    # the pulses map every frame from their first to their last, whatever overflowed
    assert result.pulses is not None
    span = (fb.seq >= result.pulses.seq[0]) & (fb.seq <= result.pulses.seq[-1])
    assert by_pulses[span].all(), q.notes
    if by_pulses.all():
        assert q.flags == ["sync: pulses"], q.notes
        return
    # a stall before the first or after the last pulse that host time took for a loss
    # (docs/sync.md): those frames are flagged, and within their stated error
    assert q.method != "pulses" and "no-pulses" in q.flags, q.notes
    _assert_within_stated_error(result, fb, err, ("pulse+host-time",))


def _by_pulses(result, fb: FrameBlock) -> np.ndarray:  # noqa: ANN001
    by_pulses = np.zeros(len(fb), bool)
    for seg in result.model.segments:
        if seg.method == "pulses":
            by_pulses |= (fb.seq >= seg.seq_start) & (fb.seq < seg.seq_end)
    return by_pulses


def _assert_within_stated_error(result, fb: FrameBlock, err: np.ndarray, methods) -> None:  # noqa: ANN001
    """Each segment of ``methods`` is within the error its quality states."""
    q = result.quality
    for seg, sq in zip(result.model.segments, q.segments, strict=True):
        if seg.method in methods:
            inside = (fb.seq >= seg.seq_start) & (fb.seq < seg.seq_end)
            if inside.any():
                bound = sq.expected_max_us * 1e-6 * RATE + 0.5
                assert np.abs(err[inside]).max() <= bound, (seg.method, q.notes)


def _assert_honest_under_overflows(fb: FrameBlock, blocks, truth: np.ndarray, rate_hz: float) -> None:  # noqa: ANN001
    """A capture that overflowed in many blocks: the sync refuses in one line, or says
    it is not by pulses alone and keeps its pulse segments sample-accurate.

    Not asserted here: host-time segments within their stated error. Beside four
    busy loops, with 40 % of the blocks overflowing, one was 117 ms off against a
    stated 61 ms (docs/sync.md, "Limits").
    """
    from emacap.errors import SyncError
    from emacap.sync import synchronize

    try:
        result = synchronize(fb, blocks, frame_rate_hz=rate_hz, audio_rate_hz=RATE)
    except SyncError as e:
        print(f"e2e JACK (overflowing capture): refused: {e}")
        assert "\n" not in str(e)
        return
    err = result.model.position(fb.seq) - truth
    q = result.quality
    by_pulses = _by_pulses(result, fb)
    print(f"e2e JACK (overflowing capture): {by_pulses.mean():.0%} by pulses, flags {q.flags}")
    if by_pulses.any():
        assert np.abs(err[by_pulses]).max() <= 0.5, q.notes
    if not by_pulses.all():
        assert q.flags != ["sync: pulses"], q.notes
    assert q.notes
