"""The corpus's files: a mono wav and a ``.npy`` array, each written at once, atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["pcm16_wav", "save_npy", "save_wav"]


def save_wav(path: Path, audio: np.ndarray, rate_hz: float, subtype: str) -> None:
    """A mono wav, encoded in memory and written at once: libsndfile's own file writes
    cost 2.6 ms per utterance against 0.9 ms this way (same bytes); 16-bit PCM, the
    default, is encoded here (:func:`pcm16_wav`, 0.2 ms)."""
    import io

    import soundfile as sf

    from ..atomic import atomic_output

    if subtype.upper().startswith("PCM"):
        audio = np.clip(audio, -1.0, 1.0)  # integer samples would wrap around
    if subtype.upper() == "PCM_16" and audio.dtype == np.float32:
        data = pcm16_wav(audio, int(rate_hz))
    else:
        buf = io.BytesIO()
        sf.write(buf, audio, int(rate_hz), subtype=subtype, format="WAV")
        data = buf.getvalue()
    with atomic_output(path) as f:
        f.write(data)


def pcm16_wav(audio: np.ndarray, rate_hz: int) -> bytes:
    """The bytes soundfile writes for mono float32 ``audio`` (within ±1) as a 16-bit
    PCM WAV: the 44-byte canonical header, then the samples as libsndfile's clipping
    conversion makes them (``f2les_clip_array``): each scaled to 32 bits and rounded
    half to even in float32, its upper 16 bits kept, full scale clipped to 32767.
    ``tests/test_export_speed.py`` checks it against soundfile."""
    # In float32 throughout (exact: the scalings are powers of two, and the upper 16
    # bits of an integer are the floor of its 2^-16th); int64 would cost ten times more.
    y = np.rint(audio * np.float32(2.0**31))
    y *= np.float32(2.0**-16)
    np.floor(y, out=y)
    np.minimum(y, np.float32(32767.0), out=y)
    pcm = y.astype("<i2").tobytes()
    header = b"".join((b"RIFF", (36 + len(pcm)).to_bytes(4, "little"), b"WAVEfmt ",
                       (16).to_bytes(4, "little"), (1).to_bytes(2, "little"),  # PCM
                       (1).to_bytes(2, "little"), rate_hz.to_bytes(4, "little"),
                       (2 * rate_hz).to_bytes(4, "little"), (2).to_bytes(2, "little"),
                       (16).to_bytes(2, "little"), b"data", len(pcm).to_bytes(4, "little")))  # fmt: skip
    return header + pcm


def save_npy(path: Path, array: np.ndarray) -> None:
    from ..atomic import atomic_output

    with atomic_output(path) as f:
        np.save(f, array, allow_pickle=False)
