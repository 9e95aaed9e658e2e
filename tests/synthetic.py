"""The tests' own synthetic data, with exact ground truth: one module for all tests.

* Sync (:func:`make_trial`, :func:`pulse_train`, :func:`delay_pulses`): frame ``k``
  is sampled at audio time ``offset_s + k / rate * (1 + drift_ppm 1e-6)`` (the
  simulator's convention). The pulse of every frame with ``seq % P == 0`` rises
  there; its edges are band-limited (an error-function step of ``edge_sigma``
  samples), as a sound card's anti-aliasing filter makes them, so the true
  mid-level crossing is exactly the frame's audio position. Host stamps, when
  asked for, are the true time on a host clock with its own drift plus a
  reception delay drawn per frame / per audio block.
* Calibration (:func:`synth`): rigid head motion and smooth articulation of the
  medina2022 layout. The head frame is the simulator's and the occlusal frame's:
  x anterior, y left, z up, ``device = R @ head + t``.

These generators are smaller and exact where the simulator is realistic;
``tests/test_synthetic.py`` checks that both follow the same conventions, and
``test_sync_synth.py`` / ``test_calibration_helpers.py`` check the generators.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import erf, sici

from emacap.model import AudioBlock, FrameBlock, FrameFlag, Recording, SensorLayout

RATE = 250.0
AUDIO_RATE = 48000.0


def pulse_train(
    n: int,
    rises: np.ndarray,
    width: float,
    *,
    amplitude: float = 0.8,
    edge_sigma: float = 0.7,
    noise: float = 0.0,
    dc: float = 0.0,
    polarity: int = 1,
    edge: str = "erf",
    seed: int = 0,
) -> np.ndarray:
    """(n,) float64 sync channel with pulses rising at fractional samples ``rises``.

    ``edge="erf"``: Gaussian-smoothed steps (``edge_sigma`` samples);
    ``edge="sinc"``: ideally low-passed steps (cut-off 0.45 × the sample rate,
    with Gibbs ringing), as a sound card's decimation filter records them.
    """
    x = np.zeros(n)
    t = np.arange(n, dtype=np.float64)
    c = edge_sigma * np.sqrt(2.0)
    reach = 12 if edge == "erf" else 600

    def step(z: np.ndarray) -> np.ndarray:
        if edge == "erf":
            return 0.5 * erf(z / c)
        return sici(2 * np.pi * 0.45 * z)[0] / np.pi

    for r in rises:
        a, b = max(int(r) - reach, 0), min(int(r + width) + reach, n)
        if b <= a:
            continue
        tt = t[a:b]
        x[a:b] += step(tt - r) - step(tt - r - width)
    rng = np.random.default_rng(seed)
    return dc + polarity * amplitude * x + noise * rng.standard_normal(n)


@dataclass
class Trial:
    frames: FrameBlock
    audio: np.ndarray  # (n, 2): speech (zeros), sync
    blocks: list[AudioBlock] | None
    truth: np.ndarray  # (n_frames,) exact audio position of each frame


def make_trial(
    seconds: float = 20.0,
    *,
    offset_s: float = 0.1,
    drift_ppm: float = 0.0,
    first_seq: int = 0,
    period: int = 250,
    noise: float = 0.01,
    polarity: int = 1,
    dc: float = 0.0,
    amplitude: float = 0.8,
    audio_s: float | None = None,
    host_jitter_s: float | None = None,
    host_drift_ppm: float = 30.0,
    block: int = 480,
    drop_pulses: tuple[int, ...] = (),
    sync_flags: bool = False,
    seed: int = 0,
) -> Trial:
    """Frames ``first_seq …`` and audio starting ``offset_s`` before the first frame."""
    n_frames = int(seconds * RATE)
    seq = np.arange(first_seq, first_seq + n_frames, dtype=np.int64)
    scale = 1.0 + drift_ppm * 1e-6
    t = offset_s + (seq - first_seq) / RATE * scale
    truth = t * AUDIO_RATE
    n_audio = int(
        round((audio_s if audio_s is not None else seconds + offset_s + 0.5) * AUDIO_RATE)
    )
    # pulses the device emits, also for frames before/after the EMA span that the audio covers
    k_lo = -int(np.ceil(offset_s * RATE / scale)) - period
    k_hi = n_frames + int(1.0 * RATE) + period
    ks = np.arange(k_lo, k_hi)
    ks = ks[(ks + first_seq) % period == 0]
    rises = (offset_s + ks / RATE * scale) * AUDIO_RATE
    keep = ~np.isin((ks + first_seq) // period, drop_pulses)
    sync = pulse_train(
        n_audio,
        rises[keep],
        0.001 * AUDIO_RATE,
        amplitude=amplitude,
        noise=noise,
        dc=dc,
        polarity=polarity,
        seed=seed,
    )
    audio = np.stack([np.zeros(n_audio), sync], axis=1).astype(np.float32)
    flags = np.zeros(n_frames, np.uint16)
    if sync_flags:
        flags[seq % period == 0] |= np.uint16(FrameFlag.SYNC)
    host_ns = np.zeros(n_frames, np.int64)
    blocks = None
    if host_jitter_s is not None:
        rng = np.random.default_rng(seed + 1)
        h0 = 5_000_000_000_000  # the host clock's reading at audio time 0, ns

        def host(t_audio: np.ndarray, n: int) -> np.ndarray:
            delay = rng.exponential(host_jitter_s, n) + 0.002
            return h0 + np.round((t_audio * (1 + host_drift_ppm * 1e-6) + delay) * 1e9).astype(
                np.int64
            )

        host_ns = host(t, n_frames)
        starts = np.arange(0, n_audio, block)
        ends = np.minimum(starts + block, n_audio)
        bh = host(ends / AUDIO_RATE, len(starts))
        blocks = [
            AudioBlock(int(a), audio[a:b], AUDIO_RATE, host_time_ns=int(h))
            for a, b, h in zip(starts, ends, bh, strict=True)
        ]
    nch = 2
    frames = FrameBlock(
        seq=seq,
        device_time_ns=np.round((seq - first_seq) * 1e9 / RATE).astype(np.int64),
        host_time_ns=host_ns,
        # sensors that move a little: neither unplugged (all zeros, rms 0: unused) nor
        # frozen at one point (a QA failure)
        positions=(1.0 + 0.05 * np.sin(np.arange(n_frames) / 25.0))[:, None, None]
        * np.ones((1, nch, 3)),
        angles=np.zeros((n_frames, nch, 2), np.float32),
        rms=np.zeros((n_frames, nch), np.float32),
        flags=flags,
    )
    return Trial(frames, audio, blocks, truth)


def delay_pulses(tr: Trial, frames: dict[int, int]) -> None:
    """Move the pulse of each frame ``k`` (a pulse frame) ``frames[k]`` samples late, in place.

    The samples around the edge are copied later; those they leave behind keep
    the resting level, so the pulse keeps its shape (a flaky trigger).
    """
    x = tr.audio[:, 1].copy()
    for k, d in frames.items():
        p = int(tr.truth[k])
        x[p - 30 + d : p + 100 + d] = tr.audio[p - 30 : p + 100, 1]
    tr.audio[:, 1] = x


REFS = [10, 11, 12]  # UI, LMA, RMA in medina2022 (0-based)
BP = [13, 14, 15]  # biteplate front, left, right on the spare channels

#: Head-frame rest positions of the medina2022 channels, mm.
HEAD_POINTS = np.array(
    [
        [-45.0, 0.0, 8.0],  # TD
        [-30.0, 0.0, 5.0],  # TB
        [-30.0, -12.0, 2.0],  # BR
        [-30.0, 12.0, 2.0],  # BL
        [-12.0, 0.0, 0.0],  # TT
        [12.0, 0.0, 14.0],  # UL
        [5.0, -24.0, 0.0],  # LC, the right lip corner
        [12.0, 0.0, -16.0],  # LL
        [2.0, 0.0, -9.0],  # LI
        [-10.0, 16.0, -12.0],  # LJ
        [2.0, 0.0, 6.0],  # UI
        [-88.0, 55.0, 12.0],  # LMA
        [-88.0, -55.0, 12.0],  # RMA
        [9.0, 0.0, 0.0],  # biteplate front
        [-35.0, 23.0, 0.0],  # biteplate left
        [-35.0, -23.0, 0.0],  # biteplate right
    ]
)
ARTICULATORS = list(range(10))


@dataclass
class Synth:
    recording: Recording
    rotation: np.ndarray  # (n, 3, 3) head → device
    translation: np.ndarray  # (n, 3) mm; device = R @ head + t
    head: np.ndarray  # (n, 16, 3) noise-free head-frame positions, mm
    axes_head: np.ndarray  # (n, 16, 3) unit coil axes, head frame


def _smooth(rng: np.random.Generator, t: np.ndarray, amp: float, fmax: float) -> np.ndarray:
    """A sum of sinusoids below ``fmax`` Hz, bounded by ``amp``."""
    out = np.zeros_like(t)
    freqs = rng.uniform(0.05, fmax, 4)
    for f in freqs:
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return amp * out / len(freqs)


def synth(
    seconds: float = 4.0,
    *,
    seed: int = 0,
    head_deg: float = 20.0,
    head_mm: float = 20.0,
    noise_mm: float = 0.0,
    articulate_mm: float = 4.0,
) -> Synth:
    """A medina2022 trial with rigid head motion and smooth articulation."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    t = np.arange(n) / RATE
    head = np.repeat(HEAD_POINTS[None], n, axis=0)
    for c in ARTICULATORS:
        for d in range(3):
            head[:, c, d] += _smooth(rng, t, articulate_mm, 6.0)
    rotvec = np.stack([_smooth(rng, t, head_deg, 1.0) for _ in range(3)], axis=1)
    base = Rotation.from_euler("z", 90, degrees=True)  # the subject faces the device's +y
    rot = (base * Rotation.from_rotvec(rotvec, degrees=True)).as_matrix()
    trans = np.array([0.0, 150.0, 20.0]) + np.stack(
        [_smooth(rng, t, head_mm, 1.0) for _ in range(3)], axis=1
    )
    dev = np.einsum("nab,ncb->nca", rot, head) + trans[:, None]
    dev += rng.normal(0.0, noise_mm, dev.shape) if noise_mm else 0.0
    axes = rng.normal(size=(16, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    axes_head = np.repeat(axes[None], n, axis=0)
    axes_dev = np.einsum("nab,ncb->nca", rot, axes_head)
    data = np.zeros((n, 16, 7), np.float32)
    data[:, :, :3] = dev
    data[:, :, 3] = np.rad2deg(np.arctan2(axes_dev[..., 1], axes_dev[..., 0]))
    data[:, :, 4] = np.rad2deg(np.arcsin(axes_dev[..., 2]))
    data[:, :, 5] = 5.0
    rec = Recording(
        SensorLayout.builtin("medina2022"),
        FrameBlock.from_pos_array(data, RATE),
        RATE,
        source="synthetic",
    )
    return Synth(rec, rot, trans, head, axes_head)


def axes_from_angles(angles: np.ndarray) -> np.ndarray:
    """(…, 2) phi/theta degrees → (…, 3) unit vectors (the convention of headcorr)."""
    phi, theta = np.deg2rad(angles[..., 0]), np.deg2rad(angles[..., 1])
    return np.stack(
        [np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)], axis=-1
    )
