"""Verify a corpus: :func:`check_corpus` (``emacap export --check``).

Every file is present and its shape matches the manifest; ``n_audio`` is exactly
``n_frames × samples_per_frame``; no NaN unless allowed (a corpus exported with
``nan="keep"`` may hold them, exactly as many frames as its manifest counts); a
truncated or corrupt file is one problem naming it; the lists equal the
manifest's splits, are disjoint and keep every group in one split; and
``stats.json`` is what the train split's arrays give. With ``probe=True`` the
ridge probe (:mod:`emacap.export.probe`) must peak at lag 0 and beat the
train-mean predictor.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import EmaError
from .loader import Corpus
from .moments import Moments
from .split import group_key

__all__ = ["CheckReport", "check_corpus"]


@dataclass
class CheckReport:
    """``problems`` found (empty: the corpus passed); ``probe`` results when run."""

    path: str
    utterances: int
    problems: list[str] = field(default_factory=list)
    probe: dict[str, Any] | None = None

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return dict(asdict(self), ok=self.ok)


def check_corpus(
    path: str | os.PathLike[str], *, allow_nan: bool = False, probe: bool = False
) -> CheckReport:
    """Check the corpus at ``path``; returns what is wrong (never raises for a bad corpus).

    Parameters
    ----------
    allow_nan : bool
        NaN positions (dropouts, gaps) are allowed in the EMA arrays. Without it,
        a corpus written with ``nan="keep"`` may hold NaN in the frames its
        manifest counts (``qa.nan_frames``), and no other.
    probe : bool
        Also run :func:`~emacap.export.probe.probe_corpus` on it.
    """
    from ..formats.wav import wav_info

    try:
        corpus = Corpus(path)
    except EmaError as err:
        return CheckReport(str(path), 0, [str(err)])
    root = Path(path)
    problems: list[str] = []
    info = corpus.info
    spf = corpus.samples_per_frame
    L = len(corpus.landmarks)
    flat = info.get("settings", {}).get("ema_shape") == "flat"
    rate = float(info["audio"]["rate_hz"])
    kept_nan = info.get("settings", {}).get("nan") == "keep"
    train = Moments.empty((L, 3))
    unread = 0
    for e in corpus.manifest:
        uid = e["id"]
        wav, npy = root / "audio" / f"{uid}.wav", root / "ema" / f"{uid}.npy"
        if e["n_audio"] != e["n_frames"] * spf:
            problems.append(f"{uid}: n_audio {e['n_audio']} is not n_frames {e['n_frames']} × {spf}")
        if not wav.is_file() or not npy.is_file():
            problems.append(f"{uid}: missing {wav.name if not wav.is_file() else npy.name}")
            continue
        try:
            n, channels, wav_rate, _ = wav_info(wav)
        except (EmaError, ValueError, OSError, EOFError) as err:
            problems.append(f"{uid}: audio/{wav.name} is truncated or corrupt ({_first_line(err)})")
            unread += 1
            continue
        ema = _load_npy(npy, problems, uid)
        if ema is None:
            unread += 1
            continue
        if (n, channels, wav_rate) != (e["n_audio"], 1, rate):
            problems.append(f"{uid}: audio/{wav.name} holds {n} samples × {channels} channel(s) "
                            f"at {wav_rate:g} Hz; the manifest says {e['n_audio']} × 1 at "
                            f"{rate:g} Hz")  # fmt: skip
        want = (e["n_frames"], 3 * L) if flat else (e["n_frames"], L, 3)
        if ema.shape != want or ema.dtype != np.float32:
            problems.append(f"{uid}: ema {ema.dtype} {ema.shape}, expected float32 {want}")
            continue
        x = np.asarray(ema).reshape(len(ema), L, 3)
        n_nan = int(np.isnan(x).any(axis=(1, 2)).sum())
        counted = (e.get("qa") or {}).get("nan_frames")
        if kept_nan and not allow_nan and n_nan != counted:
            problems.append(f"{uid}: {n_nan} frame(s) hold NaN; the manifest counts {counted}")
        elif not kept_nan and not allow_nan and n_nan:
            problems.append(f"{uid}: {n_nan} frame(s) hold NaN")
        if e["split"] == "train":
            train = train.merge(Moments.of(x))
    problems += _check_splits(root, corpus)
    if not unread:  # (without every array, the statistics cannot be recomputed)
        problems += check_stats(corpus.stats, train)
    report = CheckReport(str(path), len(corpus.manifest), problems)
    if probe:
        from .probe import probe_corpus

        result = probe_corpus(corpus)
        report.probe = result
        report.problems += result["problems"]
    return report


def _first_line(err: BaseException) -> str:
    return (str(err).splitlines() or [type(err).__name__])[0]


def _load_npy(path: Path, problems: list[str], uid: str) -> np.ndarray | None:
    """``path`` memory-mapped, or None with one problem naming it (truncated, empty,
    not an array); the data must fill the file as its header says."""
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        why = "not a numeric .npy array" if "pickle" in str(err) else _first_line(err)
        size = path.stat().st_size
        if "mmap length" in why or "EOF" in why or not size:
            why = f"{size} bytes, shorter than its header says" if size else "an empty file"
        problems.append(f"{uid}: ema/{path.name} is truncated or corrupt ({why})")
        return None


def _check_splits(root: Path, corpus: Corpus) -> list[str]:
    out = []
    lists = {}
    for name in ("train", "test"):
        p = root / f"{name}.lst"
        lists[name] = p.read_text(encoding="utf-8").split() if p.is_file() else []
        if not p.is_file():
            out.append(f"{name}.lst is missing")
        if lists[name] != corpus.ids(name):
            out.append(f"{name}.lst does not list the manifest's {name} ids")
    both = set(lists["train"]) & set(lists["test"])
    if both:
        out.append(f"{len(both)} id(s) in both train.lst and test.lst, e.g. {sorted(both)[0]}")
    group_by = corpus.info.get("settings", {}).get("group_by", "text")
    seen: dict[str, str] = {}
    for e in corpus.manifest:
        g = group_key(e, group_by)
        if seen.setdefault(g, e["split"]) != e["split"]:
            out.append(f"group {g!r} (group_by={group_by}) is in both splits, e.g. {e['id']}")
            seen[g] = "reported"
    return out


def check_stats(stats: dict[str, Any], train: Moments) -> list[str]:
    if stats.get("split") != "train":
        return ["stats.json is not of the train split"]
    try:
        mean = np.asarray(stats["mean"], np.float64)
        std = np.asarray(stats["std"], np.float64)
    except (KeyError, TypeError, ValueError):
        return ["stats.json has no mean and std arrays"]
    if mean.shape != train.mean.shape or not (
        np.allclose(mean, train.mean, rtol=1e-9, atol=1e-9, equal_nan=True)
        and np.allclose(std, train.std, rtol=1e-9, atol=1e-9, equal_nan=True)
    ):
        return ["stats.json is not the mean and std of the train split's arrays"]
    return []
