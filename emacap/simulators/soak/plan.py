"""The soak's plan and its device: the served simulator, its faults, its clock and restart.

The device is the simulator behind :class:`~emacap.simulators.servers.TcpServer`
on a clock ``speed`` times the wall clock: the simulator's frame ``k`` is sent at
``t0 + (k + 1) / rate / speed`` (by its seq, so frames the simulator drops leave
the others on time), and the device tells the host the real rate, so every
device time the host sees is the simulator's. Each connection notes the first
and last simulator seq it streamed: the seqs between them are the outages.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...model import ChannelRole, FrameBlock
from ...protocols.ema1 import encode_frames
from ..config import ClockJump, FaultConfig, LooseSensor, SimConfig
from ..engine import EmaSimulator
from ..servers import Ema1Responder, TcpServer

__all__ = ["SoakPlan", "SoakDevice", "SoakSource"]


@dataclass
class SoakPlan:
    """What one soak run does. Times are device seconds unless named ``wall``."""

    seed: int = 11
    trials: int = 8
    trial_s: float = 3.0  #: device seconds a trial records (then the 0.3 s post-roll)
    #: device seconds of session: no trial is begun after it (None: the protocol's end)
    session_s: float | None = None
    speed: float = 1.0  #: device time / wall time
    drift_ppm: float = 80.0
    dropout_rate: float = 2e-5
    dropped_frame_rate: float = 2e-4
    corrupt_byte_rate: float = 2e-6
    disconnect_every_s: float = 7.0  #: device seconds a connection lasts before a drop
    second_recorder_trial: int = 2  #: 1-based trial during which a second recorder starts
    kill_trial: int = 4  #: 1-based trial (or the first after it) in which the recorder is SIGKILLed
    restart_trial: int = 6  #: 1-based trial (or the first after it) in which the device restarts
    overflow_every_s: float = 7.0  #: device seconds between audio overflows
    #: wall seconds the restarting device is away: long enough that the recorder, which
    #: measures it by the wall clock (it cannot know the device runs ``speed`` times
    #: fast), sees it over ``max_gap_s`` too
    restart_pause_wall_s: float = 1.0
    max_gap_s: float = 0.5  #: the recorder's (``Recorder.max_gap_s``)
    postroll_s: float = 0.3  #: the recorder's
    max_sync_error_samples: float = 0.5

    def trial_wall_s(self) -> float:
        """Wall seconds a trial records (``record_trial(seconds=...)``)."""
        return self.trial_s / self.speed

    def sim_config(self, first_trial_s: float) -> SimConfig:
        """The served simulator; ``first_trial_s`` is when the first trial begins (device
        s): a reference comes loose halfway through it and the device clock jumps at 85 %
        (whether they did fall inside it is read from the run, not assumed)."""
        layout = SimConfig().layout
        refs = [c.name for c in layout if c.role is ChannelRole.REFERENCE]
        faults = FaultConfig(
            dropout_rate=self.dropout_rate,
            dropped_frame_rate=self.dropped_frame_rate,
            corrupt_byte_rate=self.corrupt_byte_rate,
            disconnect_every_s=None,
            loose_sensor=LooseSensor(refs[-1], first_trial_s + 0.5 * self.trial_s, 4.0),
            clock_jump=ClockJump(first_trial_s + 0.85 * self.trial_s, 7.3),
        )
        return SimConfig(seed=self.seed, keep_truth=False, clock_drift_ppm=self.drift_ppm,
                         audio_speech=False, faults=faults)  # fmt: skip


class SoakSource:
    """The one simulator behind every server of a run: counts what it hands out, and
    numbers it from the last restart (a restarted device's counter starts at 0)."""

    def __init__(self, cfg: SimConfig) -> None:
        self.sim = EmaSimulator(cfg)
        self.config, self.layout, self.rate_hz = cfg, self.sim.layout, self.sim.rate_hz
        self.given = 0  #: frames (delivered, not dropped) handed out so far
        self.next_seq = 0  #: the simulator seq after the last one handed out
        self.base_seq = 0  #: seq of the restart: what this device numbers 0
        self.lock = threading.Lock()

    def next_frames(self, n: int) -> FrameBlock:
        with self.lock:
            b = self.sim.next_frames(n)
            self.given += n
            if n:
                self.next_seq = int(b.seq[-1]) + 1
            if self.base_seq:
                b.seq = b.seq - self.base_seq
                b.device_time_ns = b.device_time_ns - round(self.base_seq * 1e9 / self.rate_hz)
            return b

    def restart_at(self, seq: int) -> None:
        """Leave out the frames of a device that is away, up to ``seq``; restart there."""
        with self.lock:
            while self.next_seq < seq:
                b = self.sim.next_frames(1)
                self.given += 1
                self.next_seq = int(b.seq[-1]) + 1
            self.base_seq = seq


class _Paced:
    """The source as the responder's render-ahead sees it (``rate_hz`` times ``speed``)."""

    def __init__(self, source: SoakSource, speed: float) -> None:
        self.source, self.layout, self.config = source, source.layout, source.config
        self.rate_hz = source.rate_hz * speed

    def next_frames(self, n: int) -> FrameBlock:
        return self.source.next_frames(n)


class _SeqPacedResponder(Ema1Responder):
    """An EMA1 responder that sends frame ``seq`` when it is due on the scaled clock
    (not the ``n``-th frame at ``n / rate``: dropped frames would pull the rest early)
    and tells the host the real rate. Notes the simulator seqs it streamed."""

    def __init__(self, source: SoakSource, speed: float, serial: str) -> None:
        super().__init__(_Paced(source, speed), serial=serial)  # type: ignore[arg-type]
        self.source = source
        self.real_rate_hz = source.rate_hz
        self._held = FrameBlock.empty(source.layout.n_channels)
        self.streamed: tuple[int, int] | None = None  #: (first, last) simulator seq sent

    def info(self) -> dict[str, Any]:
        return {**super().info(), "rate_hz": float(self.real_rate_hz)}

    def due(self) -> tuple[bytes, int]:
        upto = int((time.monotonic_ns() - self.start_ns) * self.sim.rate_hz // 1e9)
        while not len(self._held) or int(self._held.seq[-1]) < upto - 1:
            self._held = FrameBlock.concat([self._held, self._take(64)])
        n = int(np.searchsorted(self._held.seq, upto))
        self.made = upto
        if n == 0:
            return b"", 0
        block, self._held = self._held[:n], self._held[n:]
        if not self.streaming:
            return b"", 0
        base = self.source.base_seq
        first, last = int(block.seq[0]) + base, int(block.seq[-1]) + base
        self.streamed = (first if self.streamed is None else self.streamed[0], last)
        return encode_frames(block), len(block)


class SoakDevice(TcpServer):
    """:class:`TcpServer` on the scaled clock; :attr:`served` lists the simulator seq
    spans each connection streamed. ``first_seq``: the simulator seq this device
    (restarted) numbers 0, due at ``t0 + first_seq / rate / speed``."""

    def __init__(self, source: SoakSource, plan: SoakPlan, port: int = 0, t0_ns: int = 0,
                 first_seq: int = 0) -> None:  # fmt: skip
        super().__init__(source, port=port)  # type: ignore[arg-type]
        self.paced = _SeqPacedResponder(source, plan.speed, f"SIM-{plan.seed:04d}")
        self.responder = self.paced
        self.t0_ns, self.first_seq = t0_ns, first_seq
        self.disconnect_every_s = plan.disconnect_every_s / plan.speed
        self.served: list[tuple[int, int]] = []  #: (first, last) simulator seq per connection

    def start(self) -> SoakDevice:
        self._bind()
        self.responder.prefetch()
        self.responder.start_rendering()
        self.responder.start_ns = self.t0_ns + round(
            self.first_seq * 1e9 / self.responder.sim.rate_hz
        )
        self._thread = threading.Thread(target=self._run, name="SoakDevice", daemon=True)
        self._thread.start()
        return self

    def _serve(self, link: Any) -> bool:
        self.paced.streamed = None
        try:
            return super()._serve(link)
        finally:
            if self.paced.streamed is not None:
                self.served.append(self.paced.streamed)
