"""Carstens AG501 ``.amp`` files: raw coil amplitudes.

The header is a ``.pos`` header (:mod:`emacap.formats.pos`) followed by one
calibration line per channel, numbered from 0 as the AG501 software (and
Praat's reader) does::

    Calf_Channel_0=[ 1.0012 0.9987 ... ]     nine factors, one per transmitter

The data is little-endian float32, channel-major, nine amplitudes per channel
per sample (one per transmitter coil), shape ``(n, ch, 9)``. Amplitudes are in
the device's raw units; they are not positions and are not turned into a
:class:`~emacap.model.Recording`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Union

import numpy as np

from ..atomic import atomic_output
from ..errors import FormatError, UsageError
from ._io import parse_floats
from .pos import (
    AMP_KEY_PREFIX,
    PosHeader,
    SampledFile,
    as_samples,
    header_bytes,
    map_samples,
    probe,
    read_header,
    write_samples,
)

__all__ = ["AmpFile", "read_amp", "write_amp", "AMP_VALUES"]

PathLike = Union[str, "os.PathLike[str]"]
AMP_VALUES = 9  # transmitter coils
_NUMBER_SPLIT = re.compile(r"[\s,;]+")


@dataclass(eq=False)
class AmpFile(SampledFile):
    """An opened ``.amp`` file.

    Attributes
    ----------
    path : Path
    header : PosHeader
        The header; ``fields`` includes the ``Calf_Channel_N`` lines verbatim.
    data : (n, ch, 9) little-endian float32
        Read-only memory map of the amplitudes (no copy).
    calibration : (ch, 9) float64
        Per-channel, per-transmitter calibration factors from the header.
    """

    path: Path
    header: PosHeader
    data: np.ndarray
    calibration: np.ndarray


def _calibration(path: Path, head: bytes, header: PosHeader) -> np.ndarray:
    cal = np.empty((header.n_channels, AMP_VALUES), np.float64)
    for ch in range(header.n_channels):
        key = f"{AMP_KEY_PREFIX}{ch}"
        at = head.find(key.encode())
        if key not in header.fields:
            raise FormatError(
                f"no {key}= line ({header.n_channels} channels need "
                f"{AMP_KEY_PREFIX}0..{header.n_channels - 1})",
                path,
                header.header_size,
            )
        text = header.fields[key].strip()
        if not (text.startswith("[") and text.endswith("]")):
            raise FormatError(f"{key}={text[:60]!r}: expected [ numbers ]", path, at)
        parts = [t for t in _NUMBER_SPLIT.split(text.strip("[]")) if t]
        cal[ch] = parse_floats(parts, AMP_VALUES, f"{key}={text[:60]!r}", path, at)
    return cal


def read_amp(path: PathLike, *, lenient: bool = False) -> AmpFile:
    """Open an AG501 ``.amp`` file and memory-map its amplitudes.

    Raises
    ------
    FormatError
        As for :func:`~emacap.formats.pos.read_pos`, and for a missing or
        malformed ``Calf_Channel_N`` line.
    """
    p = Path(path)
    head, size = probe(p)
    header = read_header(p, head, size)
    if header.version == "V001":
        raise FormatError("no AG50x header: .amp files start with AG50xDATA_V00y", p, 0)
    calibration = _calibration(p, head, header)
    return AmpFile(p, header, map_samples(p, header, size, AMP_VALUES, lenient), calibration)


def write_amp(
    path: PathLike,
    data: np.ndarray,
    rate_hz: float,
    calibration: np.ndarray,
    *,
    version: str = "V003",
    extra_fields: Mapping[str, str] | None = None,
) -> None:
    """Write an ``.amp`` file atomically.

    Parameters
    ----------
    data:
        ``(n, ch, 9)`` float32 amplitudes.
    rate_hz:
        Sampling rate, Hz.
    calibration:
        ``(ch, 9)`` calibration factors, written as ``Calf_Channel_0..ch-1``.
    version:
        ``"V003"`` (default) or ``"V002"``.
    extra_fields:
        More header lines, written after the calibration lines.
    """
    arr = as_samples(data, AMP_VALUES)
    cal = np.asarray(calibration, np.float64)
    n_ch = arr.shape[1]
    if cal.shape != (n_ch, AMP_VALUES):
        raise UsageError(f"amp calibration: shape {cal.shape}, expected ({n_ch}, {AMP_VALUES})")
    if version == "V001":
        raise UsageError("--version: V001 has no header, so it cannot hold .amp calibration")
    lines = {
        f"{AMP_KEY_PREFIX}{ch}": "[ " + " ".join(repr(float(v)) for v in cal[ch]) + " ]"
        for ch in range(n_ch)
    }
    header = header_bytes(version, n_ch, rate_hz, {**lines, **dict(extra_fields or {})})
    with atomic_output(path) as f:
        f.write(header)
        write_samples(f, arr)
