"""NDI Wave TSV exports (``Example3.tsv``): tab-separated, one row per frame.

Columns::

    AudioTime[s]  MeasId  WavId                       time (s), Wave frame counter, audio sample
    then per sensor:
    Sensor N Id  Sensor N Status  X[mm] Y[mm] Z[mm]  Q0 Qx Qy Qz

Status 55 rows carry data; status 119 (and any row with empty cells) means the
sensor was not tracked: its x, y, z and quaternion become NaN.

The result is a :class:`~emacap.model.Recording`:

* channels are named ``S{N}`` after the header's ``Sensor N``;
* ``seq`` = MeasId, ``device_time_ns`` = AudioTime in ns, rate = the mean frame
  rate rounded to whole Hz. A MeasId that skips (105 → 107: the Wave lost a
  frame) gets a NaN frame at the missing seq (:func:`emacap.gaps.fill_gaps`, flag
  ``GAP_BEFORE`` on the frame after it), so frame ``i`` is always MeasId
  ``first + i`` and nothing after a gap is early;
* positions in mm in the Wave's frame; angles phi, theta of the sensor axis
  from the quaternion (:func:`emacap.protocols.rtc3d.quaternion_to_angles`);
  ``rms`` NaN (the export has none), ``extra`` 0;
* ``metadata["ndi_wave"]``: ``quaternions`` (n, ch, 4) float32 q0 qx qy qz,
  ``status`` (n, ch) int32, ``sensor_ids`` (the Id column of the first row),
  ``wav_id`` (n,) int64 audio sample index of each frame; a lost frame has NaN
  quaternions, status and wav_id -1 (:data:`STATUS_LOST`);
* ``info``: device frame, this file as the source.

The export holds positions, quaternions and ``S{N}`` names only: writing a
recording with other names, roles or labels warns once, naming what is lost.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Union

import numpy as np

from ..atomic import atomic_output
from ..errors import FormatError
from ..gaps import fill_gaps
from ..model import Channel, FrameBlock, Recording, SensorLayout
from ..protocols.rtc3d import angles_to_quaternion, quaternion_to_angles
from ..recording_info import RecordingInfo
from ._describe import check_positions, check_rate, warn_lost

__all__ = ["read_wave_tsv", "write_wave_tsv", "STATUS_OK", "STATUS_NOT_TRACKED", "STATUS_LOST"]

PathLike = Union[str, "os.PathLike[str]"]

STATUS_OK = 55
STATUS_NOT_TRACKED = 119
STATUS_LOST = -1  # no row at all: a MeasId the export skips
_LEAD = ("AudioTime[s]", "MeasId", "WavId")
_SENSOR_FIELDS = ("Id", "Status", "X[mm]", "Y[mm]", "Z[mm]", "Q0", "Qx", "Qy", "Qz")
_SENSOR_RE = re.compile(r"Sensor (\d+) (Id|Status)")
_BLOCK_ROWS = 512  # rows formatted and written at a time by write_wave_tsv


def _parse_header(cols: list[str], path: Path) -> list[str]:
    """Sensor numbers from the header row, which must follow the Wave's pattern."""
    if tuple(cols[:3]) != _LEAD:
        raise FormatError(
            f"not an NDI Wave TSV export: header starts {cols[:3]}, expected {list(_LEAD)}", path, 0
        )
    rest = cols[3:]
    if len(rest) % len(_SENSOR_FIELDS):
        raise FormatError(f"header has {len(cols)} columns: not 3 + 9 per sensor", path, 0)
    numbers = []
    for k in range(0, len(rest), len(_SENSOR_FIELDS)):
        group = rest[k : k + len(_SENSOR_FIELDS)]
        m0, m1 = _SENSOR_RE.fullmatch(group[0]), _SENSOR_RE.fullmatch(group[1])
        if not (
            m0
            and m1
            and m0.group(1) == m1.group(1)
            and m0.group(2) == "Id"
            and m1.group(2) == "Status"
            and tuple(group[2:]) == _SENSOR_FIELDS[2:]
        ):
            raise FormatError(
                f"header column {k + 4}: expected 'Sensor N Id', 'Sensor N "
                f"Status', {', '.join(_SENSOR_FIELDS[2:])}; got {group}",
                path,
                0,
            )
        numbers.append(m0.group(1))
    if not numbers:
        raise FormatError("header names no sensors", path, 0)
    return numbers


def _to_float(
    cells: np.ndarray, line_offsets: list[int], names: list[str], path: Path
) -> np.ndarray:
    """Cells → float64, empty → NaN; a bad cell is reported by line, column and offset."""
    filled = np.where(cells == "", "nan", cells)
    try:
        return filled.astype(np.float64)
    except ValueError:
        pass
    for r in range(cells.shape[0]):
        for c in range(cells.shape[1]):
            try:
                float(filled[r, c])
            except ValueError:
                raise FormatError(
                    f"line {r + 2}, column {c + 1} ({names[c]}): {str(cells[r, c])!r} "
                    "is not a number",
                    path,
                    line_offsets[r],
                ) from None
    raise AssertionError("unreachable: astype failed but every cell converts")


def read_wave_tsv(path: PathLike, *, lenient: bool = False) -> Recording:
    """Read an NDI Wave TSV export; see the module docstring for the mapping.

    ``lenient`` keeps, with a warning, positions no articulograph produces.

    Raises
    ------
    FormatError
        The header is not the Wave's, a row has the wrong number of cells, a
        cell is not a number, MeasId does not increase, the frame rate is outside
        1-10 000 Hz, or a position is implausible (names line and byte offset).
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise FormatError(f"cannot read: {e.strerror}", p) from None
    text = raw.decode("latin-1")  # one byte per character, so offsets stay byte offsets
    lines = text.split("\n")
    offsets = [0]
    for line in lines[:-1]:
        offsets.append(offsets[-1] + len(line) + 1)
    rows = [(off, ln.rstrip("\r")) for off, ln in zip(offsets, lines, strict=True) if ln.strip()]
    if not rows:
        raise FormatError("empty file: no header row", p, 0)
    header = rows[0][1].split("\t")
    numbers = _parse_header(header, p)
    body = rows[1:]
    if not body:
        raise FormatError("no data rows after the header", p, len(raw))
    split = []
    for i, (off, ln) in enumerate(body):
        cells = ln.split("\t")
        if len(cells) != len(header):
            raise FormatError(f"line {i + 2}: {len(cells)} cells, header has {len(header)}", p, off)
        split.append(cells)
    qualified = list(_LEAD) + [f"Sensor {k} {f}" for k in numbers for f in _SENSOR_FIELDS]
    values = _to_float(np.array(split, dtype=str), [off for off, _ in body], qualified, p)
    n, ch = len(body), len(numbers)

    meas = values[:, 1]
    if not np.isfinite(meas).all() or (np.diff(meas) <= 0).any():
        bad = int(np.flatnonzero(~np.isfinite(meas) | np.r_[False, np.diff(meas) <= 0])[0])
        raise FormatError(f"line {bad + 2}: MeasId {meas[bad]} does not increase", p, body[bad][0])
    sensors = values[:, 3:].reshape(n, ch, len(_SENSOR_FIELDS))
    status = np.nan_to_num(sensors[:, :, 1], nan=-1).astype(np.int32)
    pose = sensors[:, :, 2:].astype(np.float32)  # x y z q0 qx qy qz
    lost = (status != STATUS_OK) | ~np.isfinite(pose).all(axis=2)
    pose[lost] = np.nan
    row_at = [off for off, _ in body]
    check_positions(pose[:, :, :3], p, lenient, lambda f, c, a: row_at[f])
    quats = pose[:, :, 3:].copy()
    seq = meas.astype(np.int64)
    times = values[:, 0]
    rate = 0.0
    if n > 1 and seq[-1] > seq[0]:
        span = times[-1] - times[0]
        rate = float(round((seq[-1] - seq[0]) / span)) if span > 0 else math.inf
        check_rate(rate, p, body[-1][0])
    frames = FrameBlock(
        seq=seq,
        device_time_ns=np.round(times * 1e9).astype(np.int64),
        host_time_ns=np.zeros(n, np.int64),
        positions=pose[:, :, :3],
        angles=quaternion_to_angles(quats),
        rms=np.full((n, ch), np.nan, np.float32),
        flags=np.zeros(n, np.uint16),
    )
    layout = SensorLayout(
        p.stem, tuple(Channel(f"S{k}", description=f"NDI Wave Sensor {k}") for k in numbers)
    )
    ids = np.nan_to_num(sensors[0, :, 0], nan=-1).astype(int).tolist()
    filled = fill_gaps(frames)
    at = seq - seq[0]  # MeasId increases, so the filled frames count up from the first

    def spread(a: np.ndarray, fill: float) -> np.ndarray:
        out = np.full((len(filled), *a.shape[1:]), fill, a.dtype)
        out[at] = a
        return out

    return Recording(
        layout=layout,
        frames=filled,
        rate_hz=rate,
        metadata={
            "format": "ndi_wave_tsv",
            "ndi_wave": {
                "quaternions": spread(quats, np.nan),
                "status": spread(status, STATUS_LOST),
                "sensor_ids": ids,
                "wav_id": spread(np.nan_to_num(values[:, 2], nan=-1).astype(np.int64), -1),
            },
        },
        source=str(p),
        info=RecordingInfo().with_source(str(p), "NDI Wave TSV export"),
    )


def _sensor_number(name: str, i: int) -> str:
    """``S7`` → ``7`` (as read); any other name gets its 1-based position."""
    m = re.fullmatch(r"S(\d+)", name)
    return m.group(1) if m else str(i + 1)


def write_wave_tsv(path: PathLike, recording: Recording) -> None:
    """Write a recording as an NDI Wave TSV export (atomically).

    Quaternions come from ``metadata["ndi_wave"]["quaternions"]`` when present
    (a recording read by :func:`read_wave_tsv`), else from the angles
    (:func:`~emacap.protocols.rtc3d.angles_to_quaternion`). Untracked sensors
    (NaN x) are written with status 119 and empty cells; a frame the reader
    filled in for a skipped MeasId (status :data:`STATUS_LOST` throughout) is
    left out again, so the gap stays a gap. ``WavId`` comes from
    ``metadata["ndi_wave"]["wav_id"]`` or is 0. Positions and quaternions are
    written with 6 decimals, as the Wave does, or with as many more as the
    float32 value needs to read back bit for bit (:func:`_cells`); AudioTime to
    the microsecond. Names other than ``S{N}``, roles, the rest of
    ``recording.info``, rms, the extra field and the audio are lost, with one warning
    naming them.
    """
    fb = recording.frames
    n, ch = len(fb), fb.n_channels
    names_kept = all(re.fullmatch(r"S\d+", c) for c in recording.layout.names)
    also = [what for what, v in (("rms", fb.rms), ("the extra field", fb.extra))
            if np.any(np.isfinite(v) & (v != 0))]  # fmt: skip
    if recording.audio is not None:
        also.append("audio")
    warn_lost(path, recording.layout, recording.info, ("names",) if names_kept else (), also)
    meta = recording.metadata.get("ndi_wave", {})
    quats = meta.get("quaternions")
    wav_id = np.asarray(meta.get("wav_id", np.zeros(n, np.int64)))
    ids = list(meta.get("sensor_ids", range(ch)))
    numbers = [_sensor_number(c, i) for i, c in enumerate(recording.layout.names)]
    header = list(_LEAD)
    for k in numbers:
        header += [f"Sensor {k} Id", f"Sensor {k} Status", *_SENSOR_FIELDS[2:]]
    status = meta.get("status")
    with atomic_output(path) as f:
        f.write(("\t".join(header) + "\n").encode("ascii"))
        for start in range(0, n, _BLOCK_ROWS):  # a block at a time: no whole-file text
            rows = slice(start, min(start + _BLOCK_ROWS, n))
            tracked = np.isfinite(fb.positions[rows]).all(axis=2)
            lost = np.zeros(rows.stop - rows.start, bool)
            if status is not None and ch:
                lost = (np.asarray(status[rows]) == STATUS_LOST).all(axis=1)
            q = angles_to_quaternion(fb.angles[rows]) if quats is None else quats[rows]
            pose = _cells(np.concatenate([fb.positions[rows], np.asarray(q, np.float32)], axis=2),
                          tracked)  # fmt: skip
            lines = []
            for b in np.flatnonzero(~lost).tolist():
                r = rows.start + b
                cells = [f"{fb.device_time_ns[r] / 1e9:.6f}", f"{float(fb.seq[r]):.6f}",
                         f"{float(wav_id[r]):.6f}"]
                for c in range(ch):
                    if tracked[b, c]:
                        cells += [f"{float(ids[c]):.6f}", f"{STATUS_OK:.6f}", *pose[b, c]]
                    else:
                        cells += [f"{float(ids[c]):.6f}", f"{STATUS_NOT_TRACKED:.6f}"] + [""] * 7
                lines.append("\t".join(cells) + "\n")
            f.write("".join(lines).encode("ascii"))


def _cells(values: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """(n, ch, 7) float32 x y z q0 qx qy qz as text cells (object array of str; the
    cells of untracked sensors are left empty, their row writes empty cells).

    Each value is the shortest decimal that reads back as the same float32, padded
    with zeros to the Wave's six decimals: a Wave export (6 decimals) is written
    again as the same text, and a value six decimals cannot hold (below 16 mm a
    float32 step is finer than 1e-6 mm) keeps the digits it needs.
    """
    v = np.asarray(values, np.float32)
    text = np.full(v.shape, "", object)
    for at in zip(*np.nonzero(np.broadcast_to(tracked[..., None], v.shape)), strict=True):
        digits = np.format_float_positional(v[at], unique=True, trim=".")
        whole, _, frac = digits.partition(".")
        text[at] = f"{whole}.{frac.ljust(6, '0')}"
    return text
