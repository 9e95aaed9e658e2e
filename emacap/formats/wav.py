"""WAV audio through soundfile (libsndfile).

Samples are float32 with full scale ±1.0, shaped ``(n, channels)``; channel 0
is speech and channel 1 the articulograph's sync pulse in AG501 sessions.
Writing an integer subtype (``PCM_16``, ``PCM_24``, ``PCM_32``) clips to ±1.0
first, as libsndfile would otherwise wrap around.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Union

import numpy as np

from ..atomic import atomic_path
from ..errors import FormatError, UsageError
from ..model import AudioBlock
from ._io import IncrementalWriter

__all__ = [
    "read_wav",
    "write_wav",
    "WavWriter",
    "wav_info",
    "wav_levels",
    "riff_shortfall",
    "lossless_subtype",
]

PathLike = Union[str, "os.PathLike[str]"]
_INT_SUBTYPES = ("PCM_U8", "PCM_S8", "PCM_16", "PCM_24", "PCM_32")


def _soundfile() -> Any:
    import soundfile

    return soundfile


def _rate(rate_hz: float) -> int:
    r = float(rate_hz)
    if not r.is_integer() or r <= 0:
        raise UsageError(f"WAV rate must be a positive whole number of Hz, got {rate_hz}")
    return int(r)


def _as_audio(samples: np.ndarray | AudioBlock, subtype: str) -> np.ndarray:
    arr = samples.samples if isinstance(samples, AudioBlock) else np.asarray(samples, np.float32)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise UsageError(f"audio samples: shape {arr.shape}, expected (n, channels)")
    arr = arr.astype(np.float32, copy=False)
    if subtype.upper() in _INT_SUBTYPES:
        arr = np.clip(arr, -1.0, 1.0)
    return arr


def read_wav(path: PathLike) -> tuple[np.ndarray, float]:
    """Read a WAV (or any libsndfile format) file.

    Returns
    -------
    samples : (n, channels) float32
        Full scale ±1.0.
    rate_hz : float
        Sample rate, Hz.
    """
    sf = _soundfile()
    try:
        data, rate = sf.read(os.fspath(path), dtype="float32", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, OSError) as e:
        raise FormatError(f"cannot read audio: {e}", path) from None
    return data, float(rate)


def wav_info(path: PathLike) -> tuple[int, int, float, str]:
    """``(n_frames, channels, rate_hz, subtype)`` without reading the samples."""
    sf = _soundfile()
    try:
        i = sf.info(os.fspath(path))
    except (sf.LibsndfileError, RuntimeError, OSError) as e:
        raise FormatError(f"cannot read audio: {e}", path) from None
    return int(i.frames), int(i.channels), float(i.samplerate), str(i.subtype)


def riff_shortfall(path: PathLike) -> FormatError | None:
    """The problem if a RIFF/WAVE file's ``data`` chunk claims more bytes than it has.

    libsndfile reads such a file quietly up to its end (a recording cut off by
    a crash or a full disk), so the missing audio would go unnoticed. ``None``
    for complete files, non-RIFF files and streaming headers (size 0 or
    0xFFFFFFFF).
    """
    import struct

    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(12)
            if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
                return None
            pos = 12
            while pos + 8 <= size:
                f.seek(pos)
                chunk, length = struct.unpack("<4sI", f.read(8))
                if chunk == b"data":
                    have = size - pos - 8
                    if length in (0, 0xFFFFFFFF) or length <= have:
                        return None
                    return FormatError(
                        f"truncated: the data chunk declares {length} bytes, the file holds {have}",
                        path,
                        size,
                    )
                pos += 8 + length + (length & 1)
    except OSError as e:
        return FormatError(f"cannot read audio: {e.strerror}", path)
    return None


def wav_levels(
    path: PathLike,
    block_frames: int = 1 << 16,
    wrap: Callable[[Iterable[np.ndarray], int], Iterable[np.ndarray]] | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Per-channel peak and rms (full scale 1.0) of a sound file, read block by block.

    ``wrap(blocks, n_blocks)``, if given, wraps the block iterator (a progress bar).

    Returns
    -------
    peak, rms : (channels,) float64
    n_frames : int
        Frames actually read (a truncated file may hold fewer than its header says).
    """
    sf = _soundfile()
    try:
        with sf.SoundFile(os.fspath(path)) as f:
            peak = np.zeros(f.channels)
            total = np.zeros(f.channels)
            n = 0
            blocks: Iterable[np.ndarray] = f.blocks(block_frames, dtype="float32", always_2d=True)
            if wrap is not None:
                blocks = wrap(blocks, -(-f.frames // block_frames))
            for block in blocks:
                peak = np.maximum(peak, np.abs(block).max(axis=0, initial=0.0))
                total += np.square(block, dtype=np.float64).sum(axis=0)
                n += block.shape[0]
    except (sf.LibsndfileError, RuntimeError, OSError) as e:
        raise FormatError(f"cannot read audio: {e}", path) from None
    return peak, np.sqrt(total / n) if n else total, n


def lossless_subtype(samples: np.ndarray | AudioBlock) -> str:
    """``PCM_16`` when 16-bit PCM holds every sample exactly (each a whole multiple of
    2^-15 within [-1, 1), as a 16-bit recording reads), else ``FLOAT`` (32-bit
    float, which holds any float32 sample). What a converter writes, so audio from
    a float source (XDF, mview, a simulation) is not quantized on the way."""
    arr = _as_audio(samples, "FLOAT")
    # in blocks: a 15-minute stereo trial would need two 350 MB temporaries at once,
    # and float audio fails on its first block
    for a in range(0, len(arr), _CHECK_BLOCK):
        y = arr[a : a + _CHECK_BLOCK] * np.float32(32768.0)  # a power of two: exact
        if not (np.array_equal(y, np.rint(y)) and y.min() >= -32768.0 and y.max() <= 32767.0):
            return "FLOAT"
    return "PCM_16"


#: Samples per block of :func:`lossless_subtype`'s check (2 MB of float32 per channel).
_CHECK_BLOCK = 1 << 19


def write_wav(
    path: PathLike, samples: np.ndarray | AudioBlock, rate_hz: float, subtype: str = "PCM_16"
) -> None:
    """Write a whole WAV file atomically (temporary file, then rename).

    Parameters
    ----------
    samples:
        ``(n, channels)`` or ``(n,)`` float32, full scale ±1.0.
    rate_hz:
        Sample rate, Hz (a whole number).
    subtype:
        libsndfile subtype: ``PCM_16`` (default), ``PCM_24``, ``FLOAT`` …
    """
    sf = _soundfile()
    arr = _as_audio(samples, subtype)
    rate = _rate(rate_hz)
    try:
        with atomic_path(path) as tmp:
            sf.write(tmp, arr, rate, subtype=subtype, format="WAV")
    except (sf.LibsndfileError, RuntimeError, ValueError) as e:
        raise FormatError(f"cannot write audio: {e}", path) from None


class WavWriter(IncrementalWriter):
    """Append audio blocks to a WAV file as they arrive.

    libsndfile rewrites the header's sizes on :meth:`flush` and :meth:`close`,
    so a flushed file reads back up to the last flush.

    Parameters
    ----------
    path:
        Output file.
    rate_hz:
        Sample rate, Hz (whole number).
    n_channels:
        Channels per sample.
    subtype:
        libsndfile subtype, ``PCM_16`` by default.
    """

    def __init__(
        self, path: PathLike, rate_hz: float, n_channels: int, subtype: str = "PCM_16"
    ) -> None:
        sf = _soundfile()
        self.path = Path(path)
        self.rate_hz = float(_rate(rate_hz))
        self.n_channels = int(n_channels)
        self.subtype = subtype
        self.n_samples = 0
        try:
            self._file = sf.SoundFile(
                os.fspath(self.path),
                "w",
                samplerate=int(self.rate_hz),
                channels=self.n_channels,
                subtype=subtype,
                format="WAV",
            )
        except (sf.LibsndfileError, RuntimeError, ValueError) as e:
            raise FormatError(f"cannot write audio: {e}", self.path) from None

    def _write(self, samples: np.ndarray | AudioBlock) -> int:
        """Append ``(n, channels)`` float32 samples or an :class:`AudioBlock`."""
        arr = _as_audio(samples, self.subtype)
        if arr.shape[1] != self.n_channels:
            raise UsageError(f"audio block has {arr.shape[1]} channels, the file {self.n_channels}")
        self._file.write(arr)
        return int(arr.shape[0])
