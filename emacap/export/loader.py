"""Reading a corpus back: :class:`Corpus` and its training windows."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormatError, UsageError
from ..formats.sidecar import read_json

__all__ = ["Corpus"]


class Corpus:
    """A corpus written by :func:`~emacap.export.export_corpus`.

    Attributes
    ----------
    path : Path
    info : dict
        ``corpus.json``.
    manifest : list of dict
        ``manifest.jsonl``, one entry per utterance, in id order.
    stats : dict
        ``stats.json`` (train split: ``mean``, ``std`` of shape (L, 3), mm).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        meta = self.path / "corpus.json"
        if not meta.is_file():
            raise FormatError("not a corpus: no corpus.json", self.path)
        self.info: dict[str, Any] = read_json(meta)
        self.manifest = read_manifest(self.path / "manifest.jsonl")
        self.stats: dict[str, Any] = read_json(self.path / "stats.json")
        self._by_id = {e["id"]: e for e in self.manifest}

    @property
    def samples_per_frame(self) -> int:
        return int(self.info["samples_per_frame"])

    @property
    def landmarks(self) -> list[str]:
        return list(self.info["landmarks"])

    def ids(self, split: str | None = None) -> list[str]:
        """Ids of ``split`` (``train``, ``test``; ``None``: all), in id order."""
        return [e["id"] for e in self.manifest if split is None or e["split"] == split]

    def entry(self, uid: str) -> dict[str, Any]:
        try:
            return self._by_id[uid]
        except KeyError:
            raise UsageError(f"id: {uid!r} is not in the corpus {self.path}") from None

    def audio(self, uid: str) -> np.ndarray:
        """``(n_audio,)`` float32, full scale ±1, at ``info["audio"]["rate_hz"]``."""
        from ..formats.wav import read_wav

        self.entry(uid)
        samples, _ = read_wav(self.path / "audio" / f"{uid}.wav")
        return samples[:, 0]

    def ema(self, uid: str) -> np.ndarray:
        """``(n_frames, L, 3)`` float32 positions, mm, in ``info["frame"]`` (whatever
        shape the files have on disk)."""
        self.entry(uid)
        a = np.load(self.path / "ema" / f"{uid}.npy", allow_pickle=False)
        return a.reshape(len(a), -1, 3)

    def windows(
        self, split: str, length: int = 15, hop: int | None = None
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Aligned training windows of ``split``.

        Parameters
        ----------
        length : int
            Frames per window (15: 300 ms at 50 frames/s).
        hop : int, optional
            Frames between window starts (default ``length``: no overlap).

        Yields
        ------
        audio : (length * samples_per_frame,) float32
        ema : (length, L, 3) float32, mm
            Window ``j`` of an utterance covers frames ``j*hop … j*hop+length-1``
            and exactly the audio of those frames.
        """
        hop = length if hop is None else hop
        if length < 1 or hop < 1:
            raise UsageError(f"length, hop: {length}, {hop}: both must be >= 1 frame")
        spf = self.samples_per_frame
        for uid in self.ids(split):
            audio, ema = self.audio(uid), self.ema(uid)
            for start in range(0, len(ema) - length + 1, hop):
                yield audio[start * spf : (start + length) * spf], ema[start : start + length]

    def torch_dataset(self, split: str, length: int = 15, hop: int | None = None) -> Any:
        """The windows of ``split`` as a ``torch.utils.data.Dataset`` of tensor pairs.

        Raises
        ------
        UsageError
            PyTorch is not installed (nothing else in emacap needs it).
        """
        try:
            import torch
            from torch.utils.data import Dataset
        except ImportError:
            raise UsageError("torch_dataset: PyTorch is not installed (pip install torch); "
                             "Corpus.windows gives the same pairs as numpy arrays") from None
        pairs = list(self.windows(split, length, hop))

        class _Windows(Dataset):  # type: ignore[misc]
            def __len__(self) -> int:
                return len(pairs)

            def __getitem__(self, i: int) -> tuple[Any, Any]:
                a, e = pairs[i]
                return torch.from_numpy(a), torch.from_numpy(e)

        return _Windows()


def read_manifest(path: Path) -> list[dict[str, Any]]:
    """The entries of a ``manifest.jsonl`` (a bad line is a FormatError with its offset)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise FormatError(f"cannot read the manifest: {e.strerror}", path) from None
    out, offset = [], 0
    for line in data.splitlines(keepends=True):
        if line.strip():
            try:
                out.append(json.loads(line))
            except ValueError as e:
                raise FormatError(f"manifest line is not JSON ({e})", path, offset) from None
        offset += len(line)
    return out
