"""Configuration of the software articulograph: :class:`SimConfig` and :class:`FaultConfig`.

Both are plain dataclasses that validate themselves on construction (raising
:class:`~emacap.errors.UsageError` that names the bad field) and round-trip
through JSON-able dicts (:meth:`SimConfig.to_dict` / :meth:`SimConfig.from_dict`),
which is how a trial's metadata and a session manifest record them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from ..errors import UsageError
from ..model import ChannelRole, SensorLayout
from .articulation import check_layout_names
from .tasks import TASKS

__all__ = ["SimConfig", "FaultConfig", "LooseSensor", "ClockJump", "MIN_RATE_HZ", "MAX_RATE_HZ"]

MIN_RATE_HZ = 100.0
MAX_RATE_HZ = 1250.0


def _check(ok: bool, name: str, message: str) -> None:
    if not ok:
        raise UsageError(f"{name}: {message}")


def _finite(value: float, name: str, lo: float = -math.inf, hi: float = math.inf) -> None:
    _check(
        isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi,
        name,
        f"{value!r} is not a number in [{lo:g}, {hi:g}]",
    )


@dataclass(frozen=True)
class LooseSensor:
    """A sensor that comes loose: from ``at_s`` (s of device time) it slides ``shift_mm``.

    The shift happens over 0.2 s and is in the head frame, so for a reference
    sensor its distance to the other references changes by about ``shift_mm``.
    """

    channel: str
    at_s: float
    shift_mm: float

    def __post_init__(self) -> None:
        _check(bool(self.channel), "loose_sensor", "needs a channel name")
        _finite(self.at_s, "loose_sensor.at_s", 0.0)
        _finite(self.shift_mm, "loose_sensor.shift_mm", -200.0, 200.0)


@dataclass(frozen=True)
class ClockJump:
    """The device clock and its sampling schedule slip by ``jump_ms`` at ``at_s`` (device s)."""

    at_s: float
    jump_ms: float

    def __post_init__(self) -> None:
        _finite(self.at_s, "clock_jump.at_s", 0.0)
        _finite(self.jump_ms, "clock_jump.jump_ms", -1e6, 1e6)


@dataclass(frozen=True)
class FaultConfig:
    """Injected faults. All rates are probabilities in [0, 1].

    Attributes
    ----------
    dropout_rate:
        Per sensor and frame, the chance that a dropout burst starts there.
        Bursts last a geometric number of frames, ``dropout_mean_frames`` on average.
    dropout_mode:
        ``"nan"`` (sensor not tracked: NaN x, y, z) or ``"rms"`` (tracked badly:
        high rms and positions off by several mm).
    dropout_mean_frames:
        Mean burst length, frames.
    loose_sensor:
        A sensor that comes loose, see :class:`LooseSensor`.
    dropped_frame_rate:
        Per frame, the chance that the frame never reaches the host (seq jumps).
    corrupt_byte_rate:
        Per byte, the chance of a flip, insertion or deletion on the wire. Applied
        by the transport servers (:mod:`emacap.simulators.servers`) through
        :func:`emacap.simulators.faults.corrupt_bytes`, not by the engine.
    disconnect_every_s:
        The servers drop the connection this often (s); ``None``: never.
    clock_jump:
        A slip of the device clock, see :class:`ClockJump`.
    """

    dropout_rate: float = 0.0
    dropout_mode: str = "nan"
    dropout_mean_frames: float = 20.0
    loose_sensor: LooseSensor | None = None
    dropped_frame_rate: float = 0.0
    corrupt_byte_rate: float = 0.0
    disconnect_every_s: float | None = None
    clock_jump: ClockJump | None = None

    def __post_init__(self) -> None:
        for name in ("dropout_rate", "dropped_frame_rate", "corrupt_byte_rate"):
            _finite(getattr(self, name), f"faults.{name}", 0.0, 1.0)
        _check(
            self.dropout_mode in ("nan", "rms"),
            "faults.dropout_mode",
            f"{self.dropout_mode!r} is not 'nan' or 'rms'",
        )
        _finite(self.dropout_mean_frames, "faults.dropout_mean_frames", 1.0, 1e6)
        if self.disconnect_every_s is not None:
            _finite(self.disconnect_every_s, "faults.disconnect_every_s", 1e-3)
        _check(self.dropped_frame_rate < 1.0, "faults.dropped_frame_rate", "must be below 1")

    @property
    def any_frame_faults(self) -> bool:
        return bool(
            self.dropout_rate or self.loose_sensor or self.dropped_frame_rate or self.clock_jump
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FaultConfig:
        d = dict(d)
        if d.get("loose_sensor") is not None:
            d["loose_sensor"] = LooseSensor(**d["loose_sensor"])
        if d.get("clock_jump") is not None:
            d["clock_jump"] = ClockJump(**d["clock_jump"])
        return cls(**_known(cls, d, "faults"))


def _known(cls: type, d: dict[str, Any], what: str) -> dict[str, Any]:
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise UsageError(f"{what}: unknown field(s) {', '.join(unknown)}")
    return d


@dataclass(frozen=True)
class SimConfig:
    """Everything that determines a simulated recording; equal configs give equal data.

    Attributes
    ----------
    seed:
        Seed of every random choice (speech, head motion, noise, faults).
    rate_hz:
        EMA frame rate, Hz, 100 … 1250.
    layout:
        Sensor channels. Articulator and reference names must be ones the
        simulator knows (see :data:`emacap.simulators.articulation.SENSOR_NAMES`);
        unused channels are not tracked (NaN) unless ``biteplate`` is set.
    audio_rate_hz:
        Audio sample rate, Hz.
    noise_mm:
        Standard deviation of the sensor position noise per axis, mm.
    head_motion:
        Slow drift and occasional nods. Without it the head stays at its
        (non-identity) rest pose in the device.
    head_max_deg, head_max_mm:
        Bounds of the head's rotation angle (degrees) and translation (mm) away
        from its rest pose.
    clock_offset_s, clock_drift_ppm:
        Frame ``k`` is sampled at audio time
        ``clock_offset_s + k / rate_hz * (1 + clock_drift_ppm * 1e-6)`` s.
    pulse_period:
        Frames between sync pulses (``None``: ``round(rate_hz)``, one per second).
    pulse_width_s, pulse_amplitude:
        Sync pulse length (s) and height (full scale).
    sync_noise:
        Standard deviation of Gaussian noise on the sync channel, full scale.
    speech:
        Talk (True) or hold the rest posture and stay silent (False).
    audio_speech:
        Synthesize the speech audio channel. False leaves it silent while the
        articulation still talks: about 10x faster audio for sync work.
    biteplate:
        Put biteplate sensors (front, left, right; in the occlusal plane z = 0 of
        the head frame, moving with the head) on the first three unused channels
        (named ``BPF``, ``BPL``, ``BPR`` in :attr:`EmaSimulator.layout`).
    task:
        What the subject does (:data:`emacap.simulators.tasks.TASKS`): ``speech``
        (talk, or the rest posture when ``speech`` is False), ``biteplate`` (hold
        the bite plate, still), ``palate`` (trace the palate with the tongue tip,
        front to back) or ``rest`` (still, mouth closed); the calibration tasks are
        silent.
    keep_truth:
        Keep ground truth for every frame (memory grows ~50 kB/s at 250 Hz, 16 ch).
    faults:
        Injected faults, see :class:`FaultConfig`.
    """

    seed: int = 0
    rate_hz: float = 250.0
    layout: SensorLayout = field(default_factory=lambda: SensorLayout.builtin("medina2022"))
    audio_rate_hz: float = 48000.0
    noise_mm: float = 0.15
    head_motion: bool = True
    head_max_deg: float = 10.0
    head_max_mm: float = 10.0
    clock_offset_s: float = 0.0
    clock_drift_ppm: float = 0.0
    pulse_period: int | None = None
    pulse_width_s: float = 0.001
    pulse_amplitude: float = 0.8
    sync_noise: float = 0.0
    speech: bool = True
    audio_speech: bool = True
    biteplate: bool = False
    task: str = "speech"
    keep_truth: bool = True
    faults: FaultConfig = field(default_factory=FaultConfig)

    def __post_init__(self) -> None:
        _check(isinstance(self.seed, int) and 0 <= self.seed < 2**63, "seed", "must be an int >= 0")
        _finite(self.rate_hz, "rate_hz", MIN_RATE_HZ, MAX_RATE_HZ)
        _finite(self.audio_rate_hz, "audio_rate_hz", 8000.0, 192000.0)
        _check(float(self.audio_rate_hz).is_integer(), "audio_rate_hz", "must be whole Hz")
        _finite(self.noise_mm, "noise_mm", 0.0, 50.0)
        _finite(self.head_max_deg, "head_max_deg", 0.0, 90.0)
        _finite(self.head_max_mm, "head_max_mm", 0.0, 200.0)
        _finite(self.clock_offset_s, "clock_offset_s", -3600.0, 3600.0)
        _finite(self.clock_drift_ppm, "clock_drift_ppm", -10000.0, 10000.0)
        if self.pulse_period is not None:
            _check(
                isinstance(self.pulse_period, int) and self.pulse_period >= 1,
                "pulse_period",
                f"{self.pulse_period!r} is not a whole number of frames >= 1",
            )
        _finite(self.pulse_width_s, "pulse_width_s", 10.0 / self.audio_rate_hz, 1.0)
        _finite(self.pulse_amplitude, "pulse_amplitude", 0.0, 1.0)
        _finite(self.sync_noise, "sync_noise", 0.0, 1.0)
        _check(self.task in TASKS, "task", f"{self.task!r} is not one of {', '.join(TASKS)}")
        _check(isinstance(self.layout, SensorLayout), "layout", "must be a SensorLayout")
        worn = [c.name for c in self.layout if c.role is not ChannelRole.UNUSED]
        check_layout_names(worn, "layout")
        _check(isinstance(self.faults, FaultConfig), "faults", "must be a FaultConfig")
        jump = self.faults.clock_jump
        if jump is not None:
            # Later frames must still be sampled after earlier ones.
            _check(
                jump.jump_ms > -1000.0 / self.rate_hz,
                "clock_jump.jump_ms",
                f"{jump.jump_ms:g} ms would sample frames out of order at {self.rate_hz:g} Hz "
                f"(must be > {-1000.0 / self.rate_hz:g})",
            )
        if self.faults.loose_sensor is not None:
            try:
                self.layout.index(self.faults.loose_sensor.channel)
            except UsageError as e:
                raise UsageError(f"loose_sensor.channel: {e}") from None

    @property
    def period_frames(self) -> int:
        """Frames between sync pulses."""
        return self.pulse_period if self.pulse_period is not None else max(1, round(self.rate_hz))

    def replace(self, **changes: Any) -> SimConfig:
        """A copy with some fields changed (validated again)."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        unknown = sorted(set(changes) - set(d))
        if unknown:
            raise UsageError(f"SimConfig: unknown field(s) {', '.join(unknown)}")
        d.update(changes)
        return SimConfig(**d)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict; the layout is stored in full (:meth:`SensorLayout.to_dict`)."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["layout"] = self.layout.to_dict()
        d["faults"] = self.faults.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SimConfig:
        d = dict(_known(cls, dict(d), "SimConfig"))
        if isinstance(d.get("layout"), dict):
            d["layout"] = SensorLayout.from_dict(d["layout"])
        if isinstance(d.get("faults"), dict):
            d["faults"] = FaultConfig.from_dict(d["faults"])
        return cls(**d)
