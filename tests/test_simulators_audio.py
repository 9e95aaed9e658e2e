"""The simulated audio follows the articulation; the sync channel's noise option."""

from __future__ import annotations

import numpy as np
import pytest

from emacap.simulators import EmaSimulator, SimConfig
from emacap.simulators.articulation import P
from emacap.simulators.audio import render_sync
from emacap.simulators.clock import DeviceClock
from emacap.simulators.motion import MotionStream
from emacap.sync.pulses import detect_edges

WIN = 480  # 10 ms at 48 kHz


@pytest.fixture(scope="module")
def talk() -> dict[str, np.ndarray]:
    cfg = SimConfig(seed=5)
    sim = EmaSimulator(cfg)
    sim.next_frames(250 * 30)
    audio = sim.next_audio(48000 * 30).samples[:, 0].astype(np.float64)
    truth = sim.truth
    pos = truth.audio_position.astype(np.int64)
    ok = (pos > WIN) & (pos < len(audio) - WIN)
    seg = np.stack([audio[p - WIN // 2 : p + WIN // 2] for p in pos[ok]])
    head = truth.positions_head[ok].astype(np.float64)
    lay = sim.layout
    par = MotionStream(cfg).sample(truth.audio_position[ok] / 48000)
    return {
        "vowel": (par[:, P.VOICE] > 0.9) & (par[:, P.FRIC] < 0.05) & (par[:, P.NASAL] < 0.05),
        "open_vowel": (par[:, P.JAW] > 7) & (par[:, P.VOICE] > 0.9) & (par[:, P.NASAL] < 0.05),
        "voiceless_fricative": (par[:, P.FRIC] > 0.9) & (par[:, P.VOICE] < 0.1),
        "nasal": par[:, P.NASAL] > 0.9,
        "audio": audio,
        "energy_db": 10 * np.log10((seg**2).mean(axis=1) + 1e-12),
        "segments": seg,
        "lip_gap": head[:, lay.index("UL"), 2] - head[:, lay.index("LL"), 2],
        "jaw_drop": -head[:, lay.index("LI"), 2],
        "tongue_front": head[:, lay.index("TD"), 0],
    }


def _formant_peaks(segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F1 and F2 (Hz) as the peaks of the cepstrally smoothed spectral envelope."""
    nfft = 4096
    log_spec = np.log(np.abs(np.fft.rfft(segments * np.hanning(WIN), nfft, axis=1)) + 1e-9)
    cep = np.fft.irfft(log_spec, nfft, axis=1)
    cep[:, 100:-100] = 0.0  # keep quefrencies below 2 ms: the envelope, not the harmonics
    env = np.fft.rfft(cep, nfft, axis=1).real
    f = np.fft.rfftfreq(nfft, 1 / 48000)
    b1 = (f > 200) & (f < 1000)
    f1 = f[b1][np.argmax(env[:, b1], axis=1)]
    b2 = (f > 800) & (f < 2700)
    masked = np.where(f[b2][None, :] > f1[:, None] + 200, env[:, b2], -np.inf)
    return f1, f[b2][np.argmax(masked, axis=1)]


def test_level_is_speech_like(talk) -> None:
    a = talk["audio"]
    assert 0.05 < np.abs(a).max() < 1.0  # loud enough, never clipped
    rms_db = 10 * np.log10((a**2).mean())
    assert -45 < rms_db < -15
    e = talk["energy_db"]
    assert np.percentile(e, 90) - np.percentile(e, 10) > 25  # pauses and closures vs vowels


def test_open_vowels_are_louder_than_fricatives_and_nasals(talk) -> None:
    """docs/simulator.md: median 10 ms levels -18 (open vowels), -31 (voiceless
    fricatives), -30 dBFS (nasals) on seed 5; real speech differs by 10-20 dB."""
    e = talk["energy_db"]
    level = {
        k: float(np.median(e[talk[k]])) for k in ("open_vowel", "voiceless_fricative", "nasal")
    }
    assert -24 < level["open_vowel"] < -12, level
    assert level["open_vowel"] - level["voiceless_fricative"] > 8, level
    assert level["open_vowel"] - level["nasal"] > 8, level


def test_energy_follows_lip_opening(talk) -> None:
    assert np.corrcoef(talk["energy_db"], talk["lip_gap"])[0, 1] > 0.3


def test_formants_follow_jaw_and_tongue(talk) -> None:
    loud = talk["vowel"] & (talk["energy_db"] > np.percentile(talk["energy_db"], 50))
    f1, f2 = _formant_peaks(talk["segments"][loud])
    assert np.corrcoef(f1, talk["jaw_drop"][loud])[0, 1] > 0.6  # open jaw: higher F1
    assert np.corrcoef(f2, talk["tongue_front"][loud])[0, 1] > 0.4  # front tongue: higher F2


def test_no_speech_is_silent_but_pulses_stay() -> None:
    sim = EmaSimulator(SimConfig(seed=5, speech=False))
    a = sim.next_audio(48000 * 3).samples
    assert np.abs(a[:, 0]).max() < 1e-6
    assert (a[:, 1] > 0.5).sum() > 3 * 40


def test_speech_channel_can_be_skipped() -> None:
    full = EmaSimulator(SimConfig(seed=5)).next_audio(48000).samples
    fast = EmaSimulator(SimConfig(seed=5, audio_speech=False)).next_audio(48000).samples
    assert not fast[:, 0].any()
    assert np.array_equal(full[:, 1], fast[:, 1])


def test_sync_noise_is_added_and_deterministic() -> None:
    cfg = SimConfig(seed=6, sync_noise=0.01)
    a = EmaSimulator(cfg).next_audio(100_000).samples[:, 1].astype(np.float64)
    clean = render_sync(0, 100_000, DeviceClock(cfg), 250, 0.001, 0.8)
    assert np.std(a - clean) == pytest.approx(0.01, rel=0.05)
    sim = EmaSimulator(cfg)
    b = np.concatenate([sim.next_audio(n).samples[:, 1] for n in (50_001, 49_999)])
    assert np.array_equal(a.astype(np.float32), b)


def test_every_pulse_period_frame_gets_a_pulse() -> None:
    cfg = SimConfig(rate_hz=1250.0, pulse_period=1)  # a pulse every 0.8 ms, 1 ms wide
    x = render_sync(0, 4800, DeviceClock(cfg), 1, 0.0005, 0.8)
    # Frame 0 rises exactly at sample 0, on the half level itself: count from sample 1.
    edges = np.flatnonzero((x[1:-1] < 0.4) & (x[2:] >= 0.4))
    assert len(edges) == 124  # frames 1..124 rise within the first 0.1 s


def test_other_audio_rates() -> None:
    cfg = SimConfig(seed=2, audio_rate_hz=44100.0, clock_offset_s=0.01)
    sim = EmaSimulator(cfg)
    sim.next_frames(600)
    a = sim.next_audio(44100 * 2).samples
    assert np.abs(a[:, 0]).max() > 0.05
    edges = detect_edges(a[:, 1], 44100.0).positions
    pulses = sim.truth.audio_position[sim.truth.seq % 250 == 0]
    assert len(edges) == 2 and np.allclose(edges, pulses[:2], atol=0.01)
    again = EmaSimulator(cfg)
    b = np.concatenate([again.next_audio(n).samples for n in (30_000, 58_200)])
    assert np.array_equal(a, b)


def test_voice_pitch_is_the_f0_of_the_articulation() -> None:
    cfg = SimConfig(seed=9)
    audio = EmaSimulator(cfg).next_audio(48000 * 10).samples[:, 0].astype(np.float64)
    win = 1920  # 40 ms
    frames = audio[: len(audio) // win * win].reshape(-1, win)
    centre = (np.arange(len(frames)) * win + win / 2) / 48000
    par = MotionStream(cfg).sample(centre)
    vowel = (par[:, P.VOICE] > 0.95) & (par[:, P.FRIC] < 0.02) & (par[:, P.NASAL] < 0.02)
    energy = np.where(vowel, (frames**2).sum(axis=1), 0.0)
    loud = np.argsort(energy)[-5:]
    f0_true = par[loud, P.F0]
    for seg, f0 in zip(frames[loud], f0_true, strict=True):
        # Real cepstrum: the voice's period stands out from the formant envelope.
        spectrum = np.abs(np.fft.rfft(seg * np.hanning(win), 4 * win))
        cep = np.fft.irfft(np.log(spectrum + 1e-9))
        lo, hi = int(48000 / 320), int(48000 / 60)
        lag = lo + int(np.argmax(cep[lo:hi]))
        assert 48000 / lag == pytest.approx(f0, rel=0.05)
