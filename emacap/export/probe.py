"""Proof of alignment: a ridge probe from log-mel audio features to EMA.

Features of frame ``k``: log-mel energies (40 bands; a Hann window of two
frames centred on the frame's start time, where its EMA was taken) of frames
``k-C … k+C`` (``C = 3``). For each lag ``d`` in −10…+10 frames a ridge regression from the features of frame ``k`` to the EMA of
frame ``k + d`` is fitted on the train split, and the mean Pearson correlation
over landmark coordinates is measured on the test split. Aligned audio and EMA
peak at lag 0; audio shifted by 100 ms (5 frames) peaks elsewhere.

The error metric of Medina et al. (2022): the L2 distance in mm per landmark,
averaged over frames, then landmarks, then utterances; given for the probe (lag
0) and for a predictor that always outputs the train mean.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .loader import Corpus

__all__ = ["LAGS", "log_mel", "l2_error_mm", "probe_corpus"]

LAGS = range(-10, 11)
N_MELS = 40
CONTEXT = 3
RIDGE = 1.0


def _mel_bank(n_fft: int, rate_hz: float, n_mels: int) -> np.ndarray:
    def mel(f: np.ndarray) -> np.ndarray:
        return 2595.0 * np.log10(1.0 + f / 700.0)

    edges = 700.0 * (10 ** (np.linspace(0, mel(np.array(rate_hz / 2)), n_mels + 2) / 2595.0) - 1)
    f = np.fft.rfftfreq(n_fft, 1.0 / rate_hz)
    lo, mid, hi = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    return np.maximum(0.0, np.minimum((f - lo) / (mid - lo), (hi - f) / (hi - mid)))


def log_mel(audio: np.ndarray, samples_per_frame: int, rate_hz: float) -> np.ndarray:
    """``(n_frames, N_MELS)`` log-mel energies, one row per corpus frame."""
    spf = samples_per_frame
    n = len(audio) // spf
    # centred on the frame's start time, where its EMA sample was taken
    x = np.pad(audio.astype(np.float64), (spf, spf))
    idx = np.arange(n)[:, None] * spf + np.arange(2 * spf)[None, :]
    spec = np.abs(np.fft.rfft(x[idx] * np.hanning(2 * spf), axis=1)) ** 2
    return np.log(spec @ _mel_bank(2 * spf, rate_hz, N_MELS).T + 1e-10)


def _context(feat: np.ndarray) -> np.ndarray:
    padded = np.pad(feat, ((CONTEXT, CONTEXT), (0, 0)), mode="edge")
    return np.hstack([padded[i : i + len(feat)] for i in range(2 * CONTEXT + 1)])


def l2_error_mm(pred: list[np.ndarray], true: list[np.ndarray]) -> float:
    """Medina et al.'s metric over utterances of ``(n, L, 3)`` arrays (NaN frames left out)."""
    per_utt = []
    for p, t in zip(pred, true, strict=True):
        d = np.linalg.norm(p - t, axis=2)  # (n, L)
        per_utt.append(np.nanmean(np.nanmean(d, axis=0)))
    return float(np.mean(per_utt))


def _pairs(feats: list[np.ndarray], emas: list[np.ndarray], lag: int) -> tuple[np.ndarray, ...]:
    xs, ys = [], []
    for f, e in zip(feats, emas, strict=True):
        n = len(e)
        a, b = max(0, -lag), min(n, n - lag)
        if b > a:
            xs.append(f[a:b])
            ys.append(e[a + lag : b + lag].reshape(b - a, -1))
    x, y = np.vstack(xs), np.vstack(ys)
    ok = np.isfinite(y).all(axis=1)
    return x[ok], y[ok]


def probe_corpus(corpus: Corpus) -> dict[str, Any]:
    """Correlation per lag, the peak lag, and the L2 metric (module docstring).

    Returns
    -------
    dict
        ``lags``, ``correlation`` (mean r per lag), ``peak_lag``, ``l2_mm`` (probe),
        ``l2_mean_mm`` (train-mean predictor), ``problems`` (empty when the peak
        is at lag 0 and the probe beats the mean predictor).
    """
    spf = corpus.samples_per_frame
    rate = float(corpus.info["audio"]["rate_hz"])
    data: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
    for split in ("train", "test"):
        feats, emas = [], []
        for uid in corpus.ids(split):
            ema = corpus.ema(uid).astype(np.float64)
            feats.append(_context(log_mel(corpus.audio(uid), spf, rate))[: len(ema)])
            emas.append(ema)
        data[split] = (feats, emas)
    if not data["train"][0] or not data["test"][0]:
        return {"problems": ["probe: needs utterances in both splits"]}
    x_train = np.vstack(data["train"][0])
    mu, sd = x_train.mean(axis=0), x_train.std(axis=0) + 1e-9
    norm = [[(f - mu) / sd for f in data[s][0]] for s in ("train", "test")]
    corr, weights = [], {}
    for lag in LAGS:
        x, y = _pairs(norm[0], data["train"][1], lag)
        ym = y.mean(axis=0)
        x1 = np.hstack([x, np.ones((len(x), 1))])
        w = np.linalg.solve(x1.T @ x1 + RIDGE * np.eye(x1.shape[1]), x1.T @ (y - ym))
        weights[lag] = (w, ym)
        xt, yt = _pairs(norm[1], data["test"][1], lag)
        p = np.hstack([xt, np.ones((len(xt), 1))]) @ w + ym
        corr.append(float(np.nanmean([_pearson(p[:, j], yt[:, j]) for j in range(y.shape[1])])))
    peak = list(LAGS)[int(np.argmax(corr))]
    w0, ym0 = weights[0]
    pred = [(np.hstack([f, np.ones((len(f), 1))]) @ w0 + ym0).reshape(e.shape)
            for f, e in zip(norm[1], data["test"][1], strict=True)]  # fmt: skip
    mean = np.nanmean(np.vstack([e.reshape(len(e), -1) for e in data["train"][1]]), axis=0)
    l2 = l2_error_mm(pred, data["test"][1])
    l2_mean = l2_error_mm([np.broadcast_to(mean.reshape(1, *e.shape[1:]), e.shape)
                           for e in data["test"][1]], data["test"][1])  # fmt: skip
    problems = []
    if peak != 0:
        problems.append(f"probe: the audio-EMA correlation peaks at lag {peak:+d} frames, not 0: "
                        "audio and EMA are misaligned")
    if not l2 < l2_mean:
        problems.append(f"probe: its error {l2:.2f} mm is not below the train mean's "
                        f"{l2_mean:.2f} mm")
    return {"lags": list(LAGS), "correlation": corr, "peak_lag": peak, "l2_mm": l2,
            "l2_mean_mm": l2_mean, "problems": problems}  # fmt: skip


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else float("nan")
