"""The simulated audio: a speech-like channel that follows the articulation, and sync pulses.

Speech (channel 0) is a source-filter synthesis by short-time Fourier
overlap-add (5 ms hop, 10 ms periodic Hann windows, which sum to one):

* sources: glottal pulses at the F0 of the control stream (at fractional sample
  positions, their windowed spectra computed analytically), shaped to -12 dB/octave
  with +6 dB/octave lip radiation, and white noise for frication and breathiness;
* filters, one per hop from the articulation at the hop's centre: five causal
  formant resonators with F1 from jaw opening and tongue height, F2 from tongue
  frontness and lip rounding, F3 lowered by a retroflexed tip; a nasal murmur
  for nasals; a frication resonance at the phone's frication frequency;
* level: the utterance's loudness times a factor that falls to a faint voice
  bar as the tract closes (lip aperture or tongue–palate constriction, from
  :func:`~emacap.simulators.articulation.sensor_geometry`).

Sync (channel 1): the pulse of frame ``k`` (every ``k % pulse_period == 0``)
rises at audio sample position ``a_k`` (see :mod:`emacap.simulators.clock`) and
falls ``pulse_width_s`` later. Each edge is a *band-limited* step, as a sound
card's anti-alias filter makes of the device's TTL edge: the ideal step through
a low-pass at 0.45 of the sample rate (sine integral, Gibbs ringing tapered off
over ±32 samples), whose half-amplitude crossing is exactly ``a_k``. (A linear
ramp sampled at fractional positions is not band-limited: a band-limited edge
detector reads it with a ±0.04-sample bias that follows the fractional position.)
Pulses that overlap merge. Gaussian noise of ``sync_noise`` is added.
"""

from __future__ import annotations

import numpy as np
from scipy.special import sici

from .articulation import P, sensor_geometry
from .clock import DeviceClock
from .config import SimConfig
from .motion import MotionStream

__all__ = ["SpeechSynth", "render_sync", "SyncChannel", "AudioGenerator"]

_HOP_S = 0.005
_LEVEL = 0.8  # overall gain: loud vowels peak near 0.5 full scale
# Relative levels: open vowels about 12 dB above voiceless fricatives, as in speech.
_VOICE_LEVEL = 7.0
_FRIC_LEVEL = 0.05
_BREATH_LEVEL = 0.03
_EDGE_HALF = 32  # samples each side of a sync edge over which its ringing is tapered off
_EDGE_CUTOFF = 0.45  # anti-alias low-pass of the simulated sound card, fraction of the rate
_VOICED_MAX_HZ = 6000.0
_NOISE_MAX_HZ = 11000.0
_MIN_BW_HZ = 70.0  # keeps resonator tails shorter than the FFT's zero padding


def _resonator(freq: np.ndarray, bw: np.ndarray, z1: np.ndarray, fs: float) -> np.ndarray:
    """Unity-DC-gain two-pole resonators, (h, 1) params → (h, bins) responses at ``z1 = e^-jw``."""
    r = np.exp(-np.pi * bw / fs)[:, None]
    c = (2 * r * np.cos(2 * np.pi * freq / fs)[:, None]).astype(np.float64)
    return (1 - c + r * r) / (1 - c * z1 + r * r * z1 * z1)


class SpeechSynth:
    """Speech-like audio following a :class:`MotionStream`, rendered in order.

    Parameters
    ----------
    config:
        The simulation (seed, audio rate).
    motion:
        A motion stream of its own (not shared with the frame generator).
    """

    def __init__(self, config: SimConfig, motion: MotionStream) -> None:
        self.fs = float(config.audio_rate_hz)
        self.seed = config.seed
        self.motion = motion
        self.hop = max(8, round(self.fs * _HOP_S))
        self.win = 2 * self.hop
        self.nfft = 1 << int(np.ceil(np.log2(2 * self.win)))
        self.window = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(self.win) / self.win)
        self._window32 = self.window.astype(np.float32)
        # Filters are evaluated only where speech has energy: voicing up to
        # _VOICED_MAX_HZ, frication up to _NOISE_MAX_HZ; higher bins stay zero.
        freq = np.fft.rfftfreq(self.nfft, 1.0 / self.fs)
        self.nb_voiced = int(np.searchsorted(freq, min(_VOICED_MAX_HZ, 0.45 * self.fs)))
        self.nb_noise = int(np.searchsorted(freq, min(_NOISE_MAX_HZ, 0.45 * self.fs)))
        self._freq = freq[None, : self.nb_noise]
        self._z1 = np.exp(-2j * np.pi * self._freq / self.fs)
        zv = self._z1[:, : self.nb_voiced]
        # Glottal pulse shape (two poles at 150 Hz: -12 dB/octave) and lip radiation
        # (a differentiator: +6 dB/octave, nothing at DC), times the fixed F4 and F5.
        a = np.exp(-2 * np.pi * 150.0 / self.fs)

        def source(z: np.ndarray) -> np.ndarray:
            return ((1 - a) / (1 - a * z)) ** 2 * (1 - z)

        # Normalised to unit gain at 300 Hz, where the voice's energy is.
        fixed = source(zv) / abs(source(np.exp(-2j * np.pi * 300.0 / self.fs)))
        for f in (3500.0, 4500.0):
            fixed = fixed * _resonator(np.array([f]), np.array([_MIN_BW_HZ + f / 20]), zv, self.fs)
        self._fixed = fixed
        self._murmur = fixed * _resonator(np.array([260.0]), np.array([90.0]), zv, self.fs)
        self._chunk = int(self.fs)  # source chunk, samples (1 s)
        self._next_chunk = 0
        self._phase = 0.0
        # Sources from sample src_start on; hop h's window starts at h * hop (h >= -1).
        self._src_start = -self.hop
        self._pulses = np.zeros(0)  # glottal pulse positions (fractional samples) still needed
        self._noise = np.zeros(self.hop, np.float32)
        self._omega = 2 * np.pi * freq[None, : self.nb_voiced] / self.fs
        self._next_hop = -1
        self._acc = np.zeros(self.nfft)  # overlap-add accumulator from sample next_hop*hop
        self._out: list[np.ndarray] = []  # final samples from out_start on, in pieces
        self._n_out = 0
        self._out_start = 0

    def render(self, start: int, stop: int) -> np.ndarray:
        """Speech samples ``start … stop-1`` (float32); ``start`` must continue the last call."""
        if start != self._out_start:
            raise RuntimeError(
                f"speech must be rendered in order (asked {start}, at {self._out_start})"
            )
        if stop <= start:
            return np.zeros(0, np.float32)
        while self._out_start + self._n_out < stop:
            self._step()
        # Joining once keeps long renders linear in time.
        whole = np.concatenate(self._out) if len(self._out) > 1 else self._out[0]
        n = stop - start
        self._out = [whole[n:]]
        self._n_out -= n
        self._out_start = stop
        return whole[:n]

    def _step(self) -> None:
        c = self._next_chunk
        self._next_chunk += 1
        self._pulses = np.concatenate([self._pulses, self._glottal_pulses(c)])
        rng = np.random.default_rng([self.seed, 30, c])
        noise = rng.standard_normal(self._chunk, dtype=np.float32)
        self._noise = np.concatenate([self._noise, noise])
        src_end = self._src_start + len(self._noise)
        last_hop = (src_end - self.win) // self.hop  # last hop whose window is complete
        hops = np.arange(self._next_hop, last_hop + 1)
        if len(hops) == 0:
            return
        idx = (hops * self.hop - self._src_start)[:, None] + np.arange(self.win)[None, :]
        nv, nn = self.nb_voiced, self.nb_noise
        sv = self._pulse_spectrum(hops)
        # Single precision is plenty for audio and halves the FFT work.
        sn = np.fft.rfft(self._noise[idx] * self._window32, self.nfft)[:, :nn]
        hv, hn = self._filters((hops * self.hop + self.win / 2) / self.fs)
        spec = sn * hn.astype(np.complex64)
        spec[:, :nv] += (sv * hv).astype(np.complex64)
        frames = np.fft.irfft(spec, self.nfft)
        acc = self._overlap_add(frames)
        done = len(hops) * self.hop  # samples before the next hop's start are final
        final = acc[:done]
        first = self._next_hop * self.hop
        keep = final[max(0, -first) :]  # drop the priming hop's output before sample 0
        self._out.append((_LEVEL * keep).astype(np.float32))
        self._n_out += len(keep)
        self._acc = acc[done:]
        self._next_hop = int(hops[-1]) + 1
        cut = self._next_hop * self.hop - self._src_start
        self._noise = self._noise[cut:]
        self._src_start += cut
        self._pulses = self._pulses[self._pulses >= self._src_start]

    def _glottal_pulses(self, c: int) -> np.ndarray:
        """Fractional sample positions of the glottal pulses in source chunk ``c``.

        The phase (in periods) integrates F0, sampled on a 1 ms grid; a pulse
        falls where it crosses a whole number, found by linear interpolation.
        """
        step = max(1, int(self.fs) // 1000)
        grid = c * self._chunk + np.append(np.arange(0, self._chunk, step), self._chunk)
        width = np.diff(grid)
        f0 = np.maximum(self.motion.sample(grid / self.fs, slice(P.F0, P.F0 + 1))[:, 0], 40.0)
        d_phase = 0.5 * (f0[1:] + f0[:-1]) * width / self.fs
        phase = self._phase + np.concatenate([[0.0], np.cumsum(d_phase)])
        whole = np.arange(np.floor(phase[0]) + 1, np.floor(phase[-1]) + 1)
        i = np.clip(np.searchsorted(phase, whole) - 1, 0, len(d_phase) - 1)
        positions = grid[i] + (whole - phase[i]) / d_phase[i] * width[i]
        self._phase = float(phase[-1] - np.floor(phase[-1]))  # whole periods move nothing
        return positions

    def _pulse_spectrum(self, hops: np.ndarray) -> np.ndarray:
        """Spectra (h, nb_voiced) of the Hann-windowed unit pulses in each hop's window."""
        p = self._pulses
        first = np.floor(p / self.hop).astype(np.int64)
        h = np.concatenate([first - 1, first])  # the two windows that contain each pulse
        off = np.concatenate([p, p]) - h * self.hop
        use = (h >= hops[0]) & (h <= hops[-1])
        h, off = h[use], off[use]
        w = 0.5 - 0.5 * np.cos(2 * np.pi * off / self.win)
        out = np.zeros((len(hops), self.nb_voiced), np.complex128)
        np.add.at(out, h - hops[0], w[:, None] * np.exp(-1j * off[:, None] * self._omega))
        return out

    def _overlap_add(self, frames: np.ndarray) -> np.ndarray:
        """Add frames (h, nfft), frame i starting i hops after the accumulator's start."""
        h, hop = len(frames), self.hop
        m = -(-self.nfft // hop)
        padded = np.zeros((h, m * hop))
        padded[:, : self.nfft] = frames
        parts = padded.reshape(h, m, hop)
        acc = np.zeros((h + m) * hop)
        acc[: len(self._acc)] += self._acc
        for q in range(m):  # part q of frame i lands at hop i + q
            acc[q * hop : (q + h) * hop] += parts[:, q, :].reshape(-1)
        return acc

    def _filters(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Voiced and noise transfer functions (h, bins) at hop-centre times ``t`` (s)."""
        par = self.motion.sample(t)
        geo = sensor_geometry(par, ["TT"])
        jaw, tdx, tdz = par[:, P.JAW], par[:, P.TDX], par[:, P.TDZ]
        ttx, pro, spr = par[:, P.TTX], par[:, P.PRO], par[:, P.SPR]
        voice = np.clip(par[:, P.VOICE], 0, 1)
        fric = np.clip(par[:, P.FRIC], 0, 1)
        nasal = np.clip(par[:, P.NASAL], 0, 1)
        gain = np.clip(par[:, P.GAIN], 0, 1)
        ap = geo.lip_aperture
        f1 = np.clip(250 + 40 * jaw - 10 * tdz + 5 * np.minimum(ap, 10), 200, 950)
        f2 = np.maximum(np.clip(1500 + 60 * tdx - 30 * pro + 15 * spr, 650, 2600), f1 + 300)
        f3 = np.clip(2600 - 70 * np.maximum(-ttx, 0) - 20 * pro, 1700, 3300)
        fs = self.fs
        zv = self._z1[:, : self.nb_voiced]
        oral = self._fixed
        for f in (f1, f2, f3):
            oral = oral * _resonator(f, _MIN_BW_HZ + f / 20.0, zv, fs)
        openness = np.clip(geo.constriction / 6.0, 0.0, 1.0) ** 0.7
        oral_gain = voice * np.maximum(openness, 0.03) * (1 - nasal)
        hv = oral_gain[:, None] * oral + (voice * nasal * 0.6)[:, None] * self._murmur
        hv *= (_VOICE_LEVEL * gain)[:, None]
        ff = np.clip(par[:, P.FFREQ], 1.0, 0.45 * fs / 1000.0) * 1000.0
        fric_tf = _resonator(ff, ff / 3.0, self._z1, fs) * (self._freq / ff[:, None])
        hn = (_FRIC_LEVEL * fric)[:, None] * fric_tf
        hn[:, : self.nb_voiced] += (_BREATH_LEVEL * voice * openness)[:, None] * oral
        hn *= gain[:, None]
        return hv, hn


def render_sync(
    start: int,
    stop: int,
    clock: DeviceClock,
    period: int,
    width_s: float,
    amplitude: float,
) -> np.ndarray:
    """Noise-free sync channel for audio samples ``start … stop-1``, (n,) float64.

    Parameters
    ----------
    clock:
        Frame ↔ audio map; pulse ``k`` rises at ``clock.audio_position(k)``.
    period:
        A pulse at every frame with ``k % period == 0``.
    width_s, amplitude:
        Pulse length (s) and height (full scale).
    """
    n = stop - start
    out = np.zeros(n)
    fs = clock.audio_rate_hz
    width = width_s * fs
    margin = (width + _EDGE_HALF + 1) / fs
    k = clock.frames_in(start / fs - margin, stop / fs + margin)
    k = k[k % period == 0]
    if len(k) == 0:
        return out
    a = np.sort(clock.audio_position(k))
    end = a + width
    # Overlapping pulses merge: a rise inside the previous pulse, or a fall inside
    # the next, is no edge.
    rises = a[np.r_[True, a[1:] >= end[:-1]]]
    falls = end[np.r_[end[:-1] <= a[1:], True]]
    # The ideal (unfiltered) pulse train, sample by sample: +1 from each rise, -1 from each fall.
    delta = np.zeros(n + 1)
    for edges, sign in ((rises, 1.0), (falls, -1.0)):
        first = np.clip(np.ceil(edges).astype(np.int64) - start, 0, n)
        np.add.at(delta, first, sign)
    out = np.cumsum(delta[:n])
    # Plus each edge's ringing: band-limited step minus ideal step, tapered.
    for edges, sign in ((rises, 1.0), (falls, -1.0)):
        j = np.floor(edges)[:, None].astype(np.int64) + np.arange(-_EDGE_HALF, _EDGE_HALF + 1)
        t = j - edges[:, None]
        ring = 0.5 + sici(2 * np.pi * _EDGE_CUTOFF * t)[0] / np.pi - (t >= 0)
        ring *= 0.5 * (1 + np.cos(np.pi * np.clip(t / _EDGE_HALF, -1, 1)))
        inside = (j >= start) & (j < stop)
        np.add.at(out, j[inside] - start, sign * ring[inside])
    return out * amplitude


class SyncChannel:
    """The sync channel with its noise, deterministic per one-second block of samples."""

    def __init__(self, config: SimConfig, clock: DeviceClock) -> None:
        self.config = config
        self.clock = clock
        self.block = int(config.audio_rate_hz)
        self._noise_cache: dict[int, np.ndarray] = {}

    def _noise(self, b: int) -> np.ndarray:
        """Noise of block ``b``; the last two blocks are cached (renders move forward)."""
        if b not in self._noise_cache:
            rng = np.random.default_rng([self.config.seed, 31, b])
            self._noise_cache = {k: v for k, v in self._noise_cache.items() if k == b - 1}
            self._noise_cache[b] = rng.standard_normal(self.block)
        return self._noise_cache[b]

    def render(self, start: int, stop: int) -> np.ndarray:
        cfg = self.config
        out = render_sync(
            start, stop, self.clock, cfg.period_frames, cfg.pulse_width_s, cfg.pulse_amplitude
        )
        if cfg.sync_noise > 0:
            b0, b1 = start // self.block, (stop - 1) // self.block
            noise = np.concatenate([self._noise(b) for b in range(b0, b1 + 1)])
            off = start - b0 * self.block
            out += cfg.sync_noise * noise[off : off + (stop - start)]
        return out


class AudioGenerator:
    """Both channels, pulled in order: ``take(n)`` → (n, 2) float32 from the current sample."""

    def __init__(self, config: SimConfig, clock: DeviceClock) -> None:
        self.speech = SpeechSynth(config, MotionStream(config)) if config.audio_speech else None
        self.sync = SyncChannel(config, clock)
        self.position = 0

    def take(self, n: int) -> np.ndarray:
        out = np.zeros((n, 2), np.float32)
        piece = self.sync.block  # one second at a time keeps temporaries small
        for i in range(0, n, piece):
            start = self.position + i
            stop = start + min(piece, n - i)
            if self.speech is not None:
                out[i : i + stop - start, 0] = np.clip(self.speech.render(start, stop), -1, 1)
            out[i : i + stop - start, 1] = np.clip(self.sync.render(start, stop), -1, 1)
        self.position += n
        return out
