"""The simulator as a device, in process: ``sim://?seed=…&rate=…``.

Options (URL query or keyword):

``seed``
    simulator seed (default 0);
``rate``
    frame rate in Hz (default 250);
``layout``
    a built-in layout name or a layout file (default ``medina2022``);
``realtime``
    1 (default): frames arrive at their real rate; 0: as fast as they are read;
``block``
    frames per block when ``realtime=0`` (default 25);
``frames``
    stop after this many frames (default: never), making the source finite;
``biteplate``
    1: the simulated subject has a bite plate with three sensors (``BPF``,
    ``BPL``, ``BPR``, role ``biteplate``) on the layout's first unused channels
    (``medina2022``: Ch14-16); default 0.

Any other option is refused, naming it. What the simulated subject does follows
the trials: :meth:`SimDevice.cue` (called by the session's trial control as each
trial starts, :func:`cue_subject`) makes it hold the bite plate, trace the palate
with the tongue tip, rest, or speak (:data:`emacap.simulators.tasks.TASKS`).

A ``simulator`` keyword passes a ready :class:`~emacap.simulators.EmaSimulator`
(with its own faults, or keeping ground truth) instead of building one from the
options; the one built here keeps no ground truth.
"""

from __future__ import annotations

import time
from typing import Any

from ..errors import UsageError
from ..model import FrameBlock
from .base import Device, DeviceInfo

__all__ = ["SimDevice", "cue_subject"]


class SimDevice(Device):
    """:class:`~emacap.simulators.EmaSimulator` frames, paced in real time by default."""

    URL_OPTIONS = ("seed", "rate", "layout", "realtime", "block", "frames", "biteplate")

    def __init__(self, url: str = "sim://", **options: Any) -> None:
        super().__init__(url, **options)
        self.seed = int(self._option("seed", 0, int))
        self.rate_hz = float(self._option("rate", 250.0, float))
        self.layout_name = str(self._option("layout", "medina2022", str))
        self.realtime = bool(self._option("realtime", True, bool))
        self.block = int(self._option("block", 25, int))
        self.biteplate = bool(self._option("biteplate", False, bool))
        limit = self._option("frames", None, int)
        self.limit: int | None = None if limit is None else int(limit)
        if self.block < 1 or (self.limit is not None and self.limit < 0):
            raise UsageError(f"{url}: block must be >= 1 and frames >= 0")
        self.simulator: Any = options.get("simulator")
        self._made = 0
        self._t0 = 0.0

    def _open(self) -> None:
        if self.simulator is None:
            from ..model import SensorLayout
            from ..simulators import EmaSimulator
            from ..simulators.config import SimConfig

            # No ground truth: a live source may run for hours (truth grows ~50 kB/s).
            try:
                config = SimConfig(seed=self.seed, rate_hz=self.rate_hz,
                                   layout=SensorLayout.load(self.layout_name),
                                   biteplate=self.biteplate, keep_truth=False)
            except UsageError as e:  # name the URL whose option (rate=, layout=) is wrong
                raise UsageError(f"{self.url}: {e}") from None
            self.simulator = EmaSimulator(config)
        sim = self.simulator
        self.rate_hz = float(sim.rate_hz)
        self._info = DeviceInfo(model="emacap-sim", serial=f"SIM-{self.seed:04d}",
                                n_channels=sim.layout.n_channels, rate_hz=self.rate_hz,
                                sensor_names=sim.layout.names,
                                sensor_roles=[c.role.value for c in sim.layout], protocol="sim", url=self.url)
        self._t0 = time.monotonic()

    def _close(self) -> None:
        pass

    def cue(self, kind: str) -> None:
        """Tell the simulated subject what the trial starting now asks of them:
        ``speech``, ``biteplate``, ``palate`` or ``rest`` (a trial kind), from the
        next frame on (:meth:`~emacap.simulators.EmaSimulator.set_task`)."""
        if not self.is_open:
            raise UsageError(f"{self.url}: cue before the device is open")
        self.simulator.set_task(str(kind))

    @property
    def frames_made(self) -> int:
        """Frames the simulator has rendered so far (what a device-paced audio follows)."""
        return self._made

    def _read_internal(self, timeout: float | None) -> FrameBlock | None:
        n = self._due(timeout)
        if self.limit is not None:
            n = min(n, self.limit - self._made)
            if self._made >= self.limit:
                self._end_of_stream()
                return None
        if n <= 0:
            return None
        self._made += n
        return self.simulator.next_frames(n)

    def _due(self, timeout: float | None) -> int:
        """Frames to deliver now, waiting up to ``timeout`` s for the next one if paced."""
        if not self.realtime:
            return self.block
        due = int((time.monotonic() - self._t0) * self.rate_hz) - self._made
        if due > 0:
            return due
        wait = (self._made + 1) / self.rate_hz - (time.monotonic() - self._t0)
        if timeout is not None and wait > timeout:
            time.sleep(max(0.0, timeout))
            return 0
        time.sleep(max(0.0, wait))
        return max(1, int((time.monotonic() - self._t0) * self.rate_hz) - self._made)


def cue_subject(device: Device, kind: str) -> None:
    """Cue ``device``'s subject for a trial of ``kind`` (a trial kind's value): a
    ``sim://`` simulator then does what that trial asks; a real subject is told by
    the operator, so any other device is left alone."""
    if isinstance(device, SimDevice) and device.is_open:
        device.cue(kind)
