"""The simulated audio follows the articulation; the sync channel's noise option."""

from __future__ import annotations

import numpy as np
import pytest

from emacap.simulators import EmaSimulator, SimConfig
from emacap.simulators.audio import render_sync
from emacap.simulators.clock import DeviceClock

WIN = 480  # 10 ms at 48 kHz


@pytest.fixture(scope="module")
def talk() -> dict[str, np.ndarray]:
    sim = EmaSimulator(SimConfig(seed=5))
    sim.next_frames(250 * 30)
    audio = sim.next_audio(48000 * 30).samples[:, 0].astype(np.float64)
    truth = sim.truth
    pos = truth.audio_position.astype(np.int64)
    ok = (pos > WIN) & (pos < len(audio) - WIN)
    seg = np.stack([audio[p - WIN // 2 : p + WIN // 2] for p in pos[ok]])
    head = truth.positions_head[ok].astype(np.float64)
    lay = sim.layout
    return {
        "audio": audio,
        "energy_db": 10 * np.log10((seg**2).mean(axis=1) + 1e-12),
        "spectra": np.abs(np.fft.rfft(seg * np.hanning(WIN), axis=1)) ** 2,
        "lip_gap": head[:, lay.index("UL"), 2] - head[:, lay.index("LL"), 2],
        "jaw_drop": -head[:, lay.index("LI"), 2],
        "tongue_front": head[:, lay.index("TD"), 0],
    }


def _centroid(spectra: np.ndarray, lo: float, hi: float) -> np.ndarray:
    f = np.fft.rfftfreq(WIN, 1 / 48000)
    band = (f > lo) & (f < hi)
    return (spectra[:, band] * f[band]).sum(axis=1) / np.maximum(
        spectra[:, band].sum(axis=1), 1e-30
    )


def test_level_is_speech_like(talk) -> None:
    a = talk["audio"]
    assert 0.05 < np.abs(a).max() < 1.0  # loud enough, never clipped
    rms_db = 10 * np.log10((a**2).mean())
    assert -45 < rms_db < -15
    e = talk["energy_db"]
    assert np.percentile(e, 90) - np.percentile(e, 10) > 25  # pauses and closures vs vowels


def test_energy_follows_lip_opening(talk) -> None:
    assert np.corrcoef(talk["energy_db"], talk["lip_gap"])[0, 1] > 0.3


def test_formants_follow_jaw_and_tongue(talk) -> None:
    loud = talk["energy_db"] > np.percentile(talk["energy_db"], 60)
    s = talk["spectra"][loud]
    f1 = _centroid(s, 150, 1100)
    f2 = _centroid(s, 900, 2700)
    assert np.corrcoef(f1, talk["jaw_drop"][loud])[0, 1] > 0.15  # open jaw: higher F1
    assert np.corrcoef(f2, talk["tongue_front"][loud])[0, 1] > 0.3  # front tongue: higher F2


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
    edges = np.flatnonzero((x[:-1] < 0.4) & (x[1:] >= 0.4))
    assert len(edges) == 124  # frames 1..124 rise within the first 0.1 s
