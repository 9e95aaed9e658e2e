"""The software articulograph: :class:`EmaSimulator`, its :class:`GroundTruth`, and
:func:`simulate_trial`.

Frames are rendered in fixed internal blocks of :data:`FRAME_BLOCK` frames and
audio in fixed one-second blocks, each drawing from random generators keyed by
``(seed, stream, block)``; callers pull any number of frames or samples from
buffers. So a seed gives the same data however it is pulled (1000 frames at
once or ten times 100), and pulling frames never changes the audio.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import FormatError, UsageError
from ..model import AudioBlock, ChannelRole, FrameBlock, FrameFlag, Recording, SensorLayout
from ..recording_info import RecordingInfo, tool_name
from ..sensors import SENSORS, Channel
from .articulation import (
    RIGID,
    biteplate_sensors,
    check_layout_names,
    rest_position,
    sensor_geometry,
)
from .audio import AudioGenerator
from .clock import DeviceClock
from .config import SimConfig
from .faults import FaultEvent, dropout_mask, loose_offset
from .head import rest_pose, rotation_matrices
from .motion import HEAD, MotionStream
from .tasks import TASKS

__all__ = ["EmaSimulator", "GroundTruth", "simulate_trial", "simulated_layout", "trial_info",
           "FRAME_BLOCK", "PROGRESS_CHUNK_S"]

FRAME_BLOCK = 1024  # frames rendered per internal block
_ANGLE_NOISE_DEG = 0.2
# Per-sensor rms level of a well-tracked sensor; times 1 + 0.15|N| per frame it stays
# below 25 (emacap.calibration.qa's default threshold), so a clean session passes QA.
_CLEAN_RMS = (3.0, 15.0)
_BAD_RMS = (150.0, 400.0)  # rms of a badly tracked sensor ("rms" dropout mode)
_BAD_POS_MM = 4.0  # position error of a badly tracked sensor


@dataclass
class GroundTruth:
    """What the simulator really did, row ``i`` for the ``i``-th frame it delivered.

    Coordinate frames: the *head frame* has its origin at the incisal edge of
    the upper medial incisors, x anterior, y to the subject's left, z up
    (the x–y plane is the occlusal plane; the occlusal convention
    :mod:`emacap.calibration` uses). Device positions are
    ``head_rotation @ p_head + head_translation``.

    Attributes
    ----------
    seq : (n,) int64
        Seq of each delivered frame (dropped frames have no row).
    head_rotation : (n, 3, 3) float64
        Head-to-device rotation.
    head_translation : (n, 3) float64
        Head-to-device translation, mm.
    positions_head : (n, ch, 3) float32
        Noise-free head-frame sensor positions, mm (a loose sensor's real
        position; NaN for channels nobody wears).
    audio_position : (n,) float64
        Exact audio sample position of each frame's sampling instant.
    rest_rotation : (3, 3) float64, rest_translation : (3,) float64
        The head's pose without motion.
    events : list of FaultEvent
        Injected faults, in seq order.
    channel_names : list of str
        The layout's channel names, for reference.
    """

    seq: np.ndarray
    head_rotation: np.ndarray
    head_translation: np.ndarray
    positions_head: np.ndarray
    audio_position: np.ndarray
    rest_rotation: np.ndarray
    rest_translation: np.ndarray
    events: list[FaultEvent] = field(default_factory=list)
    channel_names: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    def positions_device(self) -> np.ndarray:
        """(n, ch, 3) float64 noise-free device-frame positions, mm."""
        return (
            self.positions_head.astype(np.float64) @ self.head_rotation.transpose(0, 2, 1)
            + (self.head_translation[:, None, :])
        )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write a ``.npz`` (arrays, plus events and channel names as JSON text)."""
        meta = json.dumps(
            {"events": [e.to_dict() for e in self.events], "channel_names": self.channel_names}
        )
        with open(path, "wb") as f:
            np.savez_compressed(
                f,
                seq=self.seq,
                head_rotation=self.head_rotation,
                head_translation=self.head_translation,
                positions_head=self.positions_head,
                audio_position=self.audio_position,
                rest_rotation=self.rest_rotation,
                rest_translation=self.rest_translation,
                meta=np.array(meta),
            )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GroundTruth:
        """Read a file written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in z.files if k != "meta"}
        except (OSError, ValueError, KeyError) as e:
            raise FormatError(f"not a simulator truth file ({e})", path) from None
        return cls(
            events=[FaultEvent(**e) for e in meta["events"]],
            channel_names=list(meta["channel_names"]),
            **arrays,
        )

    def summary(self) -> dict[str, Any]:
        """A few JSON-able figures for manifests."""
        from collections import Counter

        angles = np.degrees(
            np.arccos(
                np.clip(
                    (np.einsum("ji,nji->n", self.rest_rotation, self.head_rotation) - 1) / 2,
                    -1.0,
                    1.0,
                )
            )
        )
        moved = np.linalg.norm(self.head_translation - self.rest_translation, axis=1)
        return {
            "frames": len(self),
            "first_seq": int(self.seq[0]) if len(self) else None,
            "last_seq": int(self.seq[-1]) if len(self) else None,
            "first_audio_position": float(self.audio_position[0]) if len(self) else None,
            "last_audio_position": float(self.audio_position[-1]) if len(self) else None,
            "head_max_rotation_deg": float(angles.max()) if len(self) else 0.0,
            "head_max_translation_mm": float(moved.max()) if len(self) else 0.0,
            "events": dict(Counter(e.kind for e in self.events)),
        }


def simulated_layout(config: SimConfig) -> SensorLayout:
    """``config.layout`` as the simulator wears it: with ``biteplate``, its first
    unused channels are the biteplate's ``BPF``, ``BPL``, ``BPR`` (front, left,
    right; role ``biteplate``, :mod:`emacap.sensors`), those it does not have yet."""
    layout = config.layout
    if not config.biteplate:
        return layout
    have = {c.canonical for c in layout}
    spare = iter(n for n in biteplate_sensors() if n not in have)
    chans = list(layout.channels)
    for i, ch in enumerate(chans):
        if ch.role is ChannelRole.UNUSED:
            name = next(spare, None)
            if name is None:
                break
            chans[i] = Channel(name, ChannelRole.BITEPLATE, SENSORS[name].description)
    return dataclasses.replace(layout, channels=tuple(chans))


class _Channels:
    """Which model sensor each channel of the simulated layout is, and which are worn."""

    def __init__(self, layout: SensorLayout) -> None:
        self.model: list[str | None] = [
            None if ch.role is ChannelRole.UNUSED else check_layout_names([ch.name], "layout")[0]
            for ch in layout
        ]
        self.worn = np.array([m is not None for m in self.model])
        self.names = tuple(m for m in self.model if m is not None)


class EmaSimulator:
    """A live, deterministic software articulograph.

    Parameters
    ----------
    config:
        The simulation; see :class:`SimConfig`.

    Attributes
    ----------
    config : SimConfig
    layout : SensorLayout
        The layout as worn (:func:`simulated_layout`: ``config.layout``, with the
        biteplate sensors named).
    rate_hz, audio_rate_hz : float
        Frame and audio rates, Hz.
    clock : DeviceClock
        Frame ↔ audio-time map (:mod:`emacap.simulators.clock`).
    rest_rotation, rest_translation
        The head's rest pose in the device (``(3, 3)``, ``(3,)`` mm).

    Notes
    -----
    ``next_frames`` and ``next_audio`` are independent streams on the same
    clocks (see :mod:`emacap.simulators.clock`): frame ``k`` is sampled at audio
    sample position ``truth.audio_position``. ``host_time_ns`` is left 0 for the
    transports to stamp.
    """

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config if config is not None else SimConfig()
        cfg = self.config
        self.layout: SensorLayout = simulated_layout(cfg)
        self.rate_hz = float(cfg.rate_hz)
        self.audio_rate_hz = float(cfg.audio_rate_hz)
        self.clock = DeviceClock(cfg)
        self._channels = _Channels(self.layout)
        # a task switch renders again what is not delivered yet: up to a block of frames
        self._motion = MotionStream(cfg, history_s=FRAME_BLOCK / self.rate_hz + 2.0)
        self._audio: AudioGenerator | None = None
        self.rest_rotation, self.rest_translation = rest_pose(np.random.default_rng([cfg.seed, 2]))
        ch = cfg.layout.n_channels
        base_rng = np.random.default_rng([cfg.seed, 3])
        self._rms_base = base_rng.uniform(*_CLEAN_RMS, ch)
        self._dropout_carry = np.zeros(ch, np.int64)
        self._loose = self._loose_setup(base_rng)
        self._block = 0
        self._next_k = 0  # the seq after the last frame delivered
        self._switches: list[tuple[str, float]] = []  # (task, audio time s) of set_task
        self._carry_at: dict[int, np.ndarray] = {}  # dropout state at a block's start
        self._pending: list[FrameBlock] = []
        self._n_pending = 0
        self._truth_parts: dict[str, list[np.ndarray]] = {k: [] for k in _TRUTH_ARRAYS}
        self._delivered = 0
        self._events: list[FaultEvent] = []
        self._truth_cache: GroundTruth | None = None
        # a live device reads frames, its audio and its cues from three threads
        self._lock = threading.RLock()

    # --- public ----------------------------------------------------------
    def next_frames(self, n: int) -> FrameBlock:
        """The next ``n`` delivered frames (dropped frames are skipped, so seq may jump)."""
        if n < 0:
            raise UsageError(f"next_frames: n = {n} is negative")
        with self._lock:
            return self._next_frames(n)

    def _next_frames(self, n: int) -> FrameBlock:
        while self._n_pending < n:
            self._render_block()
        out: list[FrameBlock] = []
        need = n
        while need:
            head = self._pending[0]
            if len(head) <= need:
                out.append(self._pending.pop(0))
                need -= len(head)
            else:
                out.append(head[:need])
                self._pending[0] = head[need:]
                need = 0
        self._n_pending -= n
        self._delivered += n
        self._truth_cache = None
        if out:
            self._next_k = int(out[-1].seq[-1]) + 1
        return FrameBlock.concat(out) if out else FrameBlock.empty(self.layout.n_channels)

    def set_task(self, task: str) -> None:
        """The subject does ``task`` (:data:`~emacap.simulators.tasks.TASKS`) from the
        next frame on, as told at a trial's start (``sim://``, :meth:`SimDevice.cue`).

        Frames rendered but not delivered yet are rendered again; the audio follows
        from the same instant, but what is already synthesized (up to about a second
        of speech ahead of the samples taken) plays out.
        """
        if task not in TASKS:
            raise UsageError(f"task: {task!r} is not one of {', '.join(TASKS)}")
        with self._lock:
            self._set_task(task)

    def _set_task(self, task: str) -> None:
        k = self._next_k
        t_from = float(self.clock.audio_time(np.array([k]))[0])
        self._motion.set_task(task, t_from)
        if self._audio is not None and self._audio.speech is not None:
            self._audio.speech.motion.set_task(task, t_from)
        self._switches.append((task, t_from))
        self._pending, self._n_pending = [], 0
        for key, parts in self._truth_parts.items():
            whole = np.concatenate(parts) if parts else _empty_truth(key, self.layout.n_channels)
            self._truth_parts[key] = [whole[: self._delivered]]
        self._events = [e for e in self._events if e.seq < k]
        self._block = k // FRAME_BLOCK
        self._dropout_carry = self._carry_at.get(self._block, self._dropout_carry)
        self._truth_cache = None
        self._render_block(first_k=k)

    def next_audio(self, n: int) -> AudioBlock:
        """The next ``n`` audio samples, (n, 2) float32: 0 speech, 1 sync pulses."""
        if n < 0:
            raise UsageError(f"next_audio: n = {n} is negative")
        with self._lock:
            return self._next_audio(n)

    def _next_audio(self, n: int) -> AudioBlock:
        if self._audio is None:
            self._audio = AudioGenerator(self.config, self.clock)
            if self._audio.speech is not None:
                for task, t_from in self._switches:
                    self._audio.speech.motion.set_task(task, t_from)
        first = self._audio.position
        samples = self._audio.take(n)
        return AudioBlock(
            first_sample=first,
            samples=samples,
            rate_hz=self.audio_rate_hz,
            adc_time=first / self.audio_rate_hz,
        )

    def trial_chunks(
        self, seconds: float, chunk_s: float
    ) -> Iterator[tuple[FrameBlock, np.ndarray, float]]:
        """A trial of ``seconds`` from time 0, in chunks: ``(frames, audio, chunk seconds)``.

        ``frames`` are the delivered frames (seq holes where ``dropped_frame_rate``
        lost some), ``audio`` is ``(m, 2)`` float32 (speech, sync). The chunks add
        up to ``round(seconds * rate_hz)`` frames and ``round(seconds *
        audio_rate_hz)`` samples, and the data do not depend on ``chunk_s``, so a
        writer can stream a trial to disk chunk by chunk; :attr:`truth` holds the
        ground truth afterwards (it grows with the trial: about 75 kB/s at 250 Hz
        and 16 channels). Call it on a fresh simulator.
        """
        if not (math.isfinite(seconds) and seconds > 0):
            raise UsageError(f"seconds: {seconds!r} is not a positive duration")
        if not chunk_s > 0:
            raise UsageError(f"chunk_s: {chunk_s!r} is not a positive duration")
        done_s = 0.0
        while done_s < seconds:
            end_s = min(done_s + chunk_s, seconds)
            frames = self.next_frames(_count(done_s, end_s, self.rate_hz))
            audio = self.next_audio(_count(done_s, end_s, self.audio_rate_hz)).samples
            yield frames, audio, end_s - done_s
            done_s = end_s

    @property
    def truth(self) -> GroundTruth:
        """Ground truth for every frame delivered so far."""
        if not self.config.keep_truth:
            raise UsageError("keep_truth=False: this simulator keeps no ground truth")
        if self._truth_cache is None:
            n = self._delivered
            arrays = {}
            for k, parts in self._truth_parts.items():
                whole = np.concatenate(parts) if parts else _empty_truth(k, self.layout.n_channels)
                self._truth_parts[k] = [whole]
                arrays[k] = whole[:n]
            last = int(arrays["seq"][-1]) if n else -1
            self._truth_cache = GroundTruth(
                rest_rotation=self.rest_rotation,
                rest_translation=self.rest_translation,
                events=[e for e in self._events if e.seq <= last],
                channel_names=self.layout.names,
                **arrays,
            )
        return self._truth_cache

    # --- rendering -------------------------------------------------------
    def _loose_setup(self, rng: np.random.Generator) -> tuple[int, int, float, np.ndarray] | None:
        loose = self.config.faults.loose_sensor
        if loose is None:
            return None
        ch = self.layout.index(loose.channel)
        if not self._channels.worn[ch]:
            raise UsageError(f"loose_sensor: channel {loose.channel!r} is not worn")
        start = int(math.ceil(loose.at_s * self.rate_hz - 1e-9))
        me = self._channels.model[ch]
        refs = [m for m in self._channels.names if m in RIGID and m != me]
        if me in RIGID and refs:
            # Away from the other references: their distances change by about shift_mm.
            centre = np.mean([rest_position(r) for r in refs], axis=0)
            d = rest_position(me) - centre
        else:
            d = rng.normal(size=3)
        return ch, start, loose.shift_mm, d / np.linalg.norm(d)

    def _render_block(self, first_k: int = 0) -> None:
        """Render frame block ``self._block`` (its frames from seq ``first_k`` on)."""
        cfg = self.config
        b = self._block
        self._block += 1
        self._carry_at = {c: v for c, v in self._carry_at.items() if c >= b - 2}
        self._carry_at[b] = self._dropout_carry.copy()
        ch_all = self.layout.n_channels
        k = np.arange(b * FRAME_BLOCK, (b + 1) * FRAME_BLOCK, dtype=np.int64)
        n = len(k)
        t_audio = self.clock.audio_time(k)
        # frames before first_k were delivered already and are not rendered again
        motion = self._motion.sample(np.maximum(t_audio, t_audio[first_k - k[0]]) if first_k
                                     else t_audio)  # fmt: skip
        chans = self._channels
        geo = sensor_geometry(motion, list(chans.names))

        head = np.full((n, ch_all, 3), np.nan)
        head[:, chans.worn] = geo.positions
        axis_head = np.full((n, ch_all, 3), np.nan)
        axis_head[:, chans.worn] = geo.orientation
        events: list[FaultEvent] = []
        if self._loose is not None:
            lch, start, shift, direction = self._loose
            head[:, lch] += loose_offset(k, start, self.rate_hz, shift, direction)
            if k[0] <= start <= k[-1]:
                events.append(
                    FaultEvent(
                        "loose_sensor",
                        start,
                        start / self.rate_hz,
                        self.layout.channels[lch].name,
                        {"shift_mm": shift, "direction": direction.tolist()},
                    )
                )
        jump_k = self.clock.jump_k
        if jump_k is not None and k[0] <= jump_k <= k[-1]:
            jump_ms = cfg.faults.clock_jump.jump_ms  # type: ignore[union-attr]
            details = {"jump_ms": jump_ms}
            events.append(FaultEvent("clock_jump", jump_k, jump_k / self.rate_hz, None, details))

        rot = self.rest_rotation[None] @ rotation_matrices(motion[:, HEAD][:, :3])
        trans = self.rest_translation[None] + motion[:, HEAD][:, 3:]
        rot_t = rot.transpose(0, 2, 1)  # row vectors: p @ R.T is R @ p
        device = head @ rot_t + trans[:, None, :]
        axis = axis_head @ rot_t

        rng = np.random.default_rng([cfg.seed, 10, b])
        device += rng.normal(0.0, cfg.noise_mm, device.shape) if cfg.noise_mm else 0.0
        phi = np.degrees(np.arctan2(axis[..., 1], axis[..., 0]))
        theta = np.degrees(np.arcsin(np.clip(axis[..., 2], -1.0, 1.0)))
        angles = np.stack([phi, theta], axis=-1) + rng.normal(0.0, _ANGLE_NOISE_DEG, (n, ch_all, 2))
        rms = self._rms_base[None] * (1.0 + 0.15 * np.abs(rng.standard_normal((n, ch_all))))
        rms[:, ~chans.worn] = 0.0

        keep = self._tracking_faults(b, k, device, angles, rms, events)
        keep &= k >= first_k
        events = [e for e in events if e.seq >= first_k]
        flags = np.where(k % cfg.period_frames == 0, int(FrameFlag.SYNC), 0).astype(np.uint16)
        block = FrameBlock(
            seq=k[keep],
            device_time_ns=self.clock.device_time_ns(k[keep]),
            host_time_ns=np.zeros(int(keep.sum()), np.int64),
            positions=device[keep].astype(np.float32),
            angles=angles[keep].astype(np.float32),
            rms=rms[keep].astype(np.float32),
            flags=flags[keep],
        )
        self._pending.append(block)
        self._n_pending += len(block)
        events.sort(key=lambda e: e.seq)
        self._events.extend(events)
        if cfg.keep_truth:
            parts = self._truth_parts
            parts["seq"].append(k[keep])
            parts["head_rotation"].append(rot[keep])
            parts["head_translation"].append(trans[keep])
            parts["positions_head"].append(head[keep].astype(np.float32))
            parts["audio_position"].append(t_audio[keep] * cfg.audio_rate_hz)


    def _tracking_faults(self, b: int, k: np.ndarray, device: np.ndarray, angles: np.ndarray,
                         rms: np.ndarray, events: list[FaultEvent]) -> np.ndarray:
        """Dropouts (in place, into ``device``, ``angles``, ``rms`` of block ``b``, seqs
        ``k``) and lost frames; their events appended to ``events``; the frames kept."""
        n, ch_all = rms.shape
        chans = self._channels
        keep = np.ones(n, bool)
        frng = np.random.default_rng([self.config.seed, 11, b])
        f = self.config.faults
        if f.dropout_rate > 0:
            mask, self._dropout_carry, starts = dropout_mask(
                frng, n, ch_all, f.dropout_rate, f.dropout_mean_frames, self._dropout_carry
            )
            mask &= chans.worn[None, :]
            if f.dropout_mode == "nan":
                device[mask] = np.nan
                angles[mask] = np.nan
            else:
                bad = int(mask.sum())
                device[mask] += frng.normal(0.0, _BAD_POS_MM, (bad, 3))
                rms[mask] = frng.uniform(*_BAD_RMS, bad)
            for i, c, length in starts:
                if chans.worn[c]:
                    name = self.layout.channels[c].name
                    details = {"frames": length, "mode": f.dropout_mode}
                    events.append(
                        FaultEvent("dropout", int(k[i]), float(k[i]) / self.rate_hz, name, details)
                    )
        if f.dropped_frame_rate > 0:
            keep = np.asarray(frng.random(n) >= f.dropped_frame_rate)
            for lost in k[~keep].tolist():
                events.append(FaultEvent("dropped_frame", lost, lost / self.rate_hz))
        return keep

_TRUTH_ARRAYS = ("seq", "head_rotation", "head_translation", "positions_head", "audio_position")


def _empty_truth(name: str, n_channels: int) -> np.ndarray:
    shapes: dict[str, tuple[tuple[int, ...], Any]] = {
        "seq": ((0,), np.int64),
        "head_rotation": ((0, 3, 3), np.float64),
        "head_translation": ((0, 3), np.float64),
        "positions_head": ((0, n_channels, 3), np.float32),
        "audio_position": ((0,), np.float64),
    }
    shape, dtype = shapes[name]
    return np.zeros(shape, dtype)


#: Seconds rendered between two ``on_progress`` calls of :func:`simulate_trial`.
PROGRESS_CHUNK_S = 10.0


def simulate_trial(
    config: SimConfig,
    seconds: float,
    *,
    on_progress: Callable[[float], object] | None = None,
) -> tuple[Recording, GroundTruth]:
    """Simulate one trial: ``round(seconds * rate_hz)`` delivered frames and
    ``round(seconds * audio_rate_hz)`` audio samples, both from the start.

    Parameters
    ----------
    config:
        The simulation.
    seconds:
        Trial length, s.
    on_progress:
        Called with the seconds just rendered (frames and audio) after each
        :data:`PROGRESS_CHUNK_S` chunk; the calls add up to ``seconds``. The data
        do not depend on the chunking (see :class:`EmaSimulator`).

    Returns
    -------
    recording : Recording
        Frames, audio ``(n, 2)`` float32 (speech, sync) at ``audio_rate_hz``, and
        :func:`trial_info` as its ``info``.
    truth : GroundTruth
        Ground truth of those frames.
    """
    sim = EmaSimulator(config)
    blocks: list[FrameBlock] = []
    sounds: list[np.ndarray] = []
    for frames, audio, chunk_s in sim.trial_chunks(seconds, PROGRESS_CHUNK_S):
        blocks.append(frames)
        sounds.append(audio)
        if on_progress is not None:
            on_progress(chunk_s)
    rec = Recording(
        layout=sim.layout,
        frames=FrameBlock.concat(blocks),
        rate_hz=float(config.rate_hz),
        audio=sounds[0] if len(sounds) == 1 else np.concatenate(sounds),
        audio_rate_hz=float(config.audio_rate_hz),
        source="sim",
        info=trial_info(config),
    )
    return rec, sim.truth


def trial_info(config: SimConfig) -> RecordingInfo:
    """What a simulated recording means: device frame, sync pulse on audio channel 1
    (0-based), source ``"simulator"`` and one ``simulate`` step whose params are
    ``config.to_dict()`` (:meth:`SimConfig.from_dict` rebuilds the config)."""
    return (
        RecordingInfo(sync_channel=1)
        .with_source("simulator", tool=tool_name())
        .with_step("simulate", config.to_dict())
    )


def _count(start_s: float, end_s: float, rate_hz: float) -> int:
    """Samples from ``start_s`` to ``end_s``, rounded at each end as from time 0, so
    the chunks of a trial add up to ``round(seconds * rate_hz)`` exactly."""
    return int(round(end_s * rate_hz)) - int(round(start_s * rate_hz))
