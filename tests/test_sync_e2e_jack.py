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
        server = TcpServer(EmaSimulator(cfg), port=0).start()
        try:
            _connect_loopback()
            time.sleep(0.7)  # the EMA recording starts mid-stream
            with open_device(server.url) as dev:
                deadline = time.monotonic() + 6.0
                while time.monotonic() < deadline:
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
    for attempt in range(3):
        frames, blocks = _record(cfg)
        x = np.concatenate([b.samples for b in blocks])
        heard = np.flatnonzero(x[:, 0] != 0)
        first, last = int(heard[0]), int(heard[-1])  # connected .. player stopped
        played = _decode(x[first : last + 1, 0])
        if (np.diff(played) == 1).all():
            break
        print(f"e2e JACK: run {attempt + 1}: the loopback lost or repeated samples; again")
    assert (np.diff(played) == 1).all(), "the loopback lost or repeated samples in 3 runs"
    fb = FrameBlock.concat(frames)
    assert fb.seq[0] > 100 and len(fb) > 5 * 250
    # the convention: over EMA1, exactly the frames with seq % P == 0 carry SYNC
    flagged = fb.seq[(fb.flags & FrameFlag.SYNC) != 0]
    np.testing.assert_array_equal(flagged, fb.seq[fb.seq % 250 == 0])

    result = synchronize(fb, blocks, frame_rate_hz=cfg.rate_hz, audio_rate_hz=RATE)
    delay = first - int(played[0])  # capture index − playback index of the same sample
    truth = DeviceClock(cfg).audio_position(fb.seq) + delay
    err = result.model.position(fb.seq) - truth
    q = result.quality
    by_pulses = np.zeros(len(fb), bool)
    for seg in result.model.segments:
        if seg.method == "pulses":
            by_pulses |= (fb.seq >= seg.seq_start) & (fb.seq < seg.seq_end)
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
    for seg, sq in zip(result.model.segments, q.segments, strict=True):
        if seg.method == "pulse+host-time":
            inside = (fb.seq >= seg.seq_start) & (fb.seq < seg.seq_end)
            bound = sq.expected_max_us * 1e-6 * RATE + 0.5
            assert np.abs(err[inside]).max() <= bound, q.notes
