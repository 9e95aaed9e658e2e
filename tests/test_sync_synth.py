"""A minimal synthetic sync trial, with exact ground truth, for the sync tests.

Frame ``k`` is sampled at audio time ``offset_s + k / rate * (1 + drift_ppm 1e-6)``
(the simulator's convention). The pulse of every frame with ``seq % P == 0``
rises there; its edges are band-limited (an error-function step of
``edge_sigma`` samples), as a sound card's anti-aliasing filter makes them, so
the true mid-level crossing is exactly the frame's audio position. Host
stamps, when asked for, are the true time on a host clock with its own drift
plus a reception delay drawn per frame / per audio block.

The tests at the bottom check the generator itself, so the other sync tests
stand on known ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erf, sici

from emacap.model import AudioBlock, FrameBlock, FrameFlag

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
        positions=np.zeros((n_frames, nch, 3), np.float32),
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


# --- the generator's own checks -------------------------------------------------


def test_pulse_edges_cross_mid_level_at_the_requested_position():
    rises = np.array([100.25, 400.5, 700.9])
    x = pulse_train(1000, rises, 48.0, amplitude=0.8)
    for r in rises:
        # the mid level (0.4) is crossed exactly at r: evaluate the analytic step there
        i = int(r)
        assert x[i] < 0.4 < x[i + 1]
    # on an integer position the sample is exactly the mid level
    assert abs(pulse_train(200, np.array([100.0]), 48.0)[100] - 0.4) < 1e-12
    assert abs(x[:50]).max() < 1e-12
    assert abs(x[130:140] - 0.8).max() < 1e-9


def test_trial_truth_follows_the_clock_convention():
    tr = make_trial(4.0, offset_s=0.25, drift_ppm=100.0)
    k = np.arange(len(tr.truth))
    want = (0.25 + k / RATE * (1 + 100e-6)) * AUDIO_RATE
    np.testing.assert_allclose(tr.truth, want, rtol=0, atol=1e-6)
    # a pulse rises at frame 250 (seq % 250 == 0): the sync channel is high just after
    p = int(np.ceil(tr.truth[250]))
    assert tr.audio[p + 3, 1] > 0.7 and tr.audio[p - 3, 1] < 0.1


def test_host_stamps_lag_the_true_time():
    tr = make_trial(2.0, host_jitter_s=0.002)
    assert tr.blocks is not None
    lag = np.diff(tr.frames.host_time_ns.astype(np.float64)) * 1e-9
    assert abs(np.median(lag) - 1 / RATE) < 0.004
    assert sum(len(b) for b in tr.blocks) == len(tr.audio)
