"""One recording as BIDS motion files, written and read (``docs/bids.md``).

A recording ``S`` (``sub-01_ses-01_task-reading_tracksys-EMA_run-1``, the
:class:`BidsName` ``stem``) is, in ``sub-01/ses-01/motion/``:

* ``S_motion.tsv``: no header row; one column per row of ``S_channels.tsv``,
  one line per EMA frame; numbers in the shortest text that reads back to the
  same float32 (or float64) bits, ``n/a`` for an untracked sensor (NaN);
* ``S_channels.tsv``: per sensor ``<name>_x|y|z`` (``POS``, mm),
  ``<name>_phi|theta`` (``ORNT``, deg, the AG50x coil-axis azimuth and
  elevation, components ``z`` and ``y``), ``<name>_rms`` (``MISC``), and
  ``<name>_extra`` (``MISC``) when the sensor's seventh ``.pos`` values are not
  all zero; the
  sensor is the ``tracked_point``, its description the ``placement``, its role
  the ``role`` column and the coordinate frame the ``reference_frame``, both
  described in ``S_channels.json``;
* ``S_motion.json``: the motion sidecar (``SamplingFrequency``, ``TaskName``,
  ``TrackingSystemName``, channel counts, ``RecordingDuration`` …);
* ``S_emacap.json``: the whole description (layout, ``RecordingInfo``: frame,
  provenance, labels, sync and calibration records; the exact rate; the
  audio's name) that BIDS has no field for: the validator refuses unknown keys
  in ``_motion.json``, so it lives beside it and the dataset's ``.bidsignore``
  names it;
* ``S_audio.wav``: the recording's audio (BIDS motion has no audio), also in
  ``.bidsignore``;
* ``S_events.tsv`` and ``S_events.json``: its prompt, words and phones as events
  (:mod:`~emacap.formats.bids_events`).

:func:`write_motion` and :func:`read_motion` are the pair; a whole dataset is
checked and read by :mod:`~emacap.formats.bids_dataset`.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePath
from typing import Any, Union

import numpy as np

from ..atomic import write_text_atomic
from ..errors import FormatError, UsageError
from ..model import Channel, ChannelRole, FrameBlock, Recording, SensorLayout
from ..recording_info import CoordinateFrame, RecordingInfo, tool_name
from ._describe import check_positions, check_rate
from ._io import read_tsv_table
from .bids_events import read_events, write_events
from .sidecar import read_json, write_json
from .wav import lossless_subtype, read_wav, write_wav

__all__ = [
    "BIDS_VERSION",
    "BIDSIGNORE",
    "BidsName",
    "bids_label",
    "format_floats",
    "is_motion_tsv",
    "motion_files",
    "parse_floats_line",
    "read_motion",
    "write_motion",
]

PathLike = Union[str, "os.PathLike[str]"]

#: The BIDS version a dataset emacap writes declares.
BIDS_VERSION = "1.9.0"
#: What a dataset's ``.bidsignore`` lists: emacap's files that BIDS has no name for.
BIDSIGNORE = "*_emacap.json\n*_audio.wav\n*_labels.TextGrid\n"
#: Default ``tracksys`` label.
TRACKSYS = "EMA"
MOTION_SUFFIX = "_motion.tsv"
_FORMAT = "emacap-bids-motion"
_LABEL = re.compile(r"^[A-Za-z0-9]+$")
_ENTITY = re.compile(r"^(sub|ses|task|tracksys|acq|run)-([A-Za-z0-9]+)$")
_REQUIRED_COLUMNS = ("name", "component", "type", "tracked_point", "units")
#: SpatialAxes (BIDS: x, y, z toward A/P, L/R, S/I) of the frames whose axes are anatomical.
_SPATIAL_AXES = {CoordinateFrame.OCCLUSAL: "ALS", CoordinateFrame.NORMPOS: "ALS"}
_FRAME_TEXT = {
    CoordinateFrame.DEVICE: "the articulograph's own axes, mm",
    CoordinateFrame.HEAD: "head-corrected: the device axes at the reference pose of the "
                          "reference sensors, mm",
    CoordinateFrame.OCCLUSAL: "occlusal: origin at the upper incisor, x anterior along the "
                              "occlusal midline, y left, z up, mm",
    CoordinateFrame.NORMPOS: "Carstens NormPos: x anterior, y left, z up, from the reference "
                             "sensors, mm",
}  # fmt: skip
_ROLE_TEXT = {
    ChannelRole.ARTICULATOR: "on an articulator (tongue, lips, jaw)",
    ChannelRole.REFERENCE: "a reference sensor for head correction (upper incisor, mastoids)",
    ChannelRole.BITEPLATE: "on the biteplate (calibration trials only)",
    ChannelRole.UNUSED: "not in use in this recording",
}
#: Per sensor: channel suffix, BIDS type, component, units.
_FIELDS = (("x", "POS", "x", "mm"), ("y", "POS", "y", "mm"), ("z", "POS", "z", "mm"),
           ("phi", "ORNT", "z", "deg"), ("theta", "ORNT", "y", "deg"),
           ("rms", "MISC", "n/a", "n/a"), ("extra", "MISC", "n/a", "n/a"))  # fmt: skip
_FIELD_TEXT = {
    "phi": "AG50x phi: azimuth of the sensor coil axis (rotation about z), as the device gives it",
    "theta": "AG50x theta: elevation of the sensor coil axis, as the device gives it",
    "rms": "the device's fit residual (device units; larger is worse)",
    "extra": "the seventh value of the AG50x .pos sample",
}
_HARDWARE_KEYS = ("Manufacturer", "ManufacturersModelName", "DeviceSerialNumber")
_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_TO_DEG = {"deg": 1.0, "rad": 180.0 / math.pi}


def bids_label(text: str, what: str = "label") -> str:
    """``text`` as a BIDS label: its letters and digits (``P-01`` → ``P01``).

    Raises ``UsageError`` naming ``what`` when nothing is left.
    """
    label = re.sub(r"[^A-Za-z0-9]", "", str(text))
    if not label:
        raise UsageError(f"{what}: {text!r} has no letters or digits for a BIDS label")
    return label


@dataclass(frozen=True)
class BidsName:
    """The entities of one motion recording: ``sub``, ``ses``, ``task``, ``tracksys``,
    ``acq``, ``run``, in the order BIDS names them."""

    subject: str
    task: str
    session: str | None = None
    tracksys: str = TRACKSYS
    acq: str | None = None
    run: int | None = None

    def __post_init__(self) -> None:
        for what in ("subject", "task", "session", "tracksys", "acq"):
            v = getattr(self, what)
            if v is not None and not _LABEL.match(v):
                raise UsageError(f"{what}: {v!r} is not a BIDS label (letters and digits only)")
        if self.run is not None and (isinstance(self.run, bool) or int(self.run) != self.run
                                     or self.run < 0):  # fmt: skip
            raise UsageError(f"run: {self.run!r} is not a BIDS index (a whole number >= 0)")

    @property
    def stem(self) -> str:
        """``sub-01_ses-01_task-reading_tracksys-EMA_run-1``."""
        parts = [f"sub-{self.subject}", f"ses-{self.session}" if self.session else "",
                 f"task-{self.task}", f"tracksys-{self.tracksys}",
                 f"acq-{self.acq}" if self.acq else "",
                 "" if self.run is None else f"run-{self.run}"]  # fmt: skip
        return "_".join(p for p in parts if p)

    @property
    def folder(self) -> PurePath:
        """``sub-01/ses-01/motion``, relative to the dataset root."""
        ses = (f"ses-{self.session}",) if self.session else ()
        return PurePath(f"sub-{self.subject}", *ses, "motion")

    @property
    def motion_tsv(self) -> PurePath:
        """The ``_motion.tsv``'s path relative to the dataset root."""
        return self.folder / f"{self.stem}{MOTION_SUFFIX}"

    @classmethod
    def parse(cls, name: str) -> BidsName:
        """The entities of a file name ``…_<suffix>.<ext>`` (``UsageError`` if not BIDS)."""
        base = PurePath(name).name.split(".", 1)[0]
        parts = base.split("_")[:-1]
        ent: dict[str, str] = {}
        for p in parts:
            m = _ENTITY.match(p)
            if m is None or m.group(1) in ent:
                raise UsageError(f"path: {name!r} is not a BIDS motion file name "
                                 f"(at {p!r}; expected sub-<label>[_ses-<label>]_task-<label>"
                                 "_tracksys-<label>[_acq-<label>][_run-<index>]_motion.tsv)")  # fmt: skip
            ent[m.group(1)] = m.group(2)
        order = [k for k in ("sub", "ses", "task", "tracksys", "acq", "run") if k in ent]
        if list(ent) != order or not {"sub", "task", "tracksys"} <= set(ent):
            raise UsageError(f"path: {name!r} is not a BIDS motion file name (needs sub-, task- "
                             "and tracksys-, in the order sub ses task tracksys acq run)")
        if "run" in ent and not ent["run"].isdigit():
            raise UsageError(f"path: {name!r}: run-{ent['run']} is not a number")
        return cls(ent["sub"], ent["task"], ent.get("ses"), ent["tracksys"], ent.get("acq"),
                   int(ent["run"]) if "run" in ent else None)  # fmt: skip


def is_motion_tsv(path: PathLike) -> bool:
    """Whether ``path`` is named as a BIDS ``*_motion.tsv``."""
    return os.fspath(path).endswith(MOTION_SUFFIX)


def motion_files(path: PathLike) -> dict[str, Path]:
    """The files of the recording whose ``_motion.tsv`` is ``path``, by suffix:
    ``motion.tsv``, ``motion.json``, ``channels.tsv``, ``channels.json``,
    ``events.tsv``, ``events.json``, ``emacap.json``, ``audio.wav``."""
    p = Path(path)
    if not is_motion_tsv(p):
        raise UsageError(f"path: {p.name} does not end in {MOTION_SUFFIX}")
    stem = p.name[: -len(MOTION_SUFFIX)]
    return {s: p.with_name(f"{stem}_{s}") for s in (
        "motion.tsv", "motion.json", "channels.tsv", "channels.json", "events.tsv", "events.json",
        "emacap.json", "audio.wav")}


# --- numbers as text -------------------------------------------------------------


def format_floats(values: np.ndarray) -> list[str]:
    """Each value as the shortest text that reads back (``float()``) to the same bits,
    ``n/a`` for NaN.

    float32 values get float32's shortest text (``0.1``, not
    ``0.10000000149011612``); where reading that as a float64 and rounding to float32
    would not give the same value (double rounding), the float64 text of the value.
    Anything else is formatted as float64 (``repr``).
    """
    a = np.asarray(values).ravel()
    if a.dtype == np.float32:
        text = [str(v) for v in a]  # numpy's shortest round-trip text for float32
        nan = np.isnan(a)
        back = np.array([float(t) for t in text], np.float64).astype(np.float32)
        bad = np.flatnonzero((back.view(np.uint32) != a.view(np.uint32)) & ~nan)
        for i in bad.tolist():
            text[i] = repr(float(a[i]))
    else:
        text = [repr(v) for v in a.astype(np.float64).tolist()]
        nan = np.isnan(a.astype(np.float64))
    for i in np.flatnonzero(nan).tolist():
        text[i] = "n/a"
    return text


def parse_floats_line(line: str, n: int, path: PathLike, lineno: int) -> list[float]:
    """The ``n`` tab-separated numbers of one ``_motion.tsv`` line (``n/a`` is NaN)."""
    cells = line.rstrip("\r\n").split("\t")
    if len(cells) != n:
        raise FormatError(f"line {lineno}: {len(cells)} columns, but the channels.tsv "
                          f"lists {n} channels", path)  # fmt: skip
    try:
        return [math.nan if c == "n/a" else float(c) for c in cells]
    except ValueError:
        bad = next(c for c in cells if c != "n/a" and not _is_float(c))
        raise FormatError(f"line {lineno}: {bad!r} is not a number or n/a", path) from None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# --- writing ---------------------------------------------------------------------


def _channel_rows(rec: Recording) -> tuple[list[int], list[tuple[str, ...]]]:
    """The motion.tsv's columns, as indices into the frames' ``(ch * 7)`` ``.pos``
    values (x y z phi theta rms extra per sensor), and their channels.tsv rows. A
    sensor's ``extra`` is a column only when it is not all zeros."""
    columns: list[int] = []
    rows: list[tuple[str, ...]] = []
    frame = rec.info.frame.value
    has_extra = np.any(rec.frames.extra != 0, axis=0)
    for i, ch in enumerate(rec.layout.channels):
        for k, (fld, typ, comp, units) in enumerate(_FIELDS):
            if fld == "extra" and not has_extra[i]:
                continue
            columns.append(i * len(_FIELDS) + k)
            rows.append((f"{ch.name}_{fld}", comp, typ, ch.name, units, ch.description or "n/a",
                         _FIELD_TEXT.get(fld, f"{fld} position"), frame, ch.role.value))  # fmt: skip
    return columns, rows


_CHANNEL_COLUMNS = ("name", "component", "type", "tracked_point", "units", "placement",
                    "description", "reference_frame", "role")  # fmt: skip


def _check_text(values: Sequence[str], what: str) -> None:
    for v in values:
        if any(c in v for c in "\t\r\n") or v == "":
            raise UsageError(f"{what}: {v!r} cannot be a TSV cell (empty, or a tab or newline)")


def write_motion(
    path: PathLike,
    recording: Recording,
    *,
    task_name: str | None = None,
    hardware: Mapping[str, str] | None = None,
) -> list[Path]:
    """Write ``recording`` as the BIDS motion files of ``path``, a ``*_motion.tsv``
    whose name carries the entities (:class:`BidsName`).

    Parameters
    ----------
    path:
        ``…/sub-<label>[_ses-<label>]_task-<label>_tracksys-<label>[_acq-<label>]
        [_run-<index>]_motion.tsv``. Its folder must exist.
    task_name:
        ``TaskName`` of the sidecar (default: the ``task`` label).
    hardware:
        ``Manufacturer``, ``ManufacturersModelName``, ``DeviceSerialNumber`` of
        the device, where known.

    Returns
    -------
    list[Path]
        The files written (``motion.tsv``, ``channels.tsv``, ``channels.json``,
        ``motion.json``, ``events.tsv`` and ``events.json`` when there are labels
        (:mod:`~emacap.formats.bids_events`), ``emacap.json``, and ``audio.wav``
        when there is audio).
        Positions stay in ``recording.info.frame``, mm; angles in degrees.
        Nothing of the description is lost (so no ``MetadataLossWarning``) but the
        frame flags and the device/host clock stamps, which no positions file keeps.
    """
    p = Path(path)
    files = motion_files(p)
    name = BidsName.parse(p.name)
    if not p.parent.is_dir():
        raise UsageError(f"path: folder {p.parent} does not exist")
    rec = recording
    unknown = sorted(set(hardware or {}) - set(_HARDWARE_KEYS))
    if unknown:
        raise UsageError(f"hardware: {', '.join(unknown)} (the motion sidecar takes "
                         f"{', '.join(_HARDWARE_KEYS)})")  # fmt: skip
    _check_text(rec.layout.names, "recording.layout")
    _check_text([c.description for c in rec.layout if c.description], "recording.layout")
    fr = rec.frames
    columns, rows = _channel_rows(rec)
    n_cols = len(columns)
    text = format_floats(fr.to_pos_array().reshape(len(fr), -1)[:, columns]) if len(fr) else []
    lines = ["\t".join(text[r * n_cols:(r + 1) * n_cols]) + "\n" for r in range(len(fr))]
    write_text_atomic(files["motion.tsv"], "".join(lines))
    write_text_atomic(files["channels.tsv"], "".join(
        "\t".join(r) + "\n" for r in [_CHANNEL_COLUMNS, *rows]))
    write_json(files["channels.json"], _channels_sidecar(rec))
    counts = {t: sum(r[2] == t for r in rows) for t in ("POS", "ORNT", "MISC")}
    sidecar: dict[str, Any] = {
        "TaskName": task_name or name.task,
        "SamplingFrequency": float(rec.rate_hz),
        "TrackingSystemName": name.tracksys,
        **{k: str(v) for k, v in (hardware or {}).items() if v},
        "SoftwareVersions": tool_name(),
        "RecordingType": "continuous",
        "RecordingDuration": len(fr) / rec.rate_hz if rec.rate_hz else 0.0,
        "MotionChannelCount": len(rows),
        "POSChannelCount": counts["POS"],
        "ORNTChannelCount": counts["ORNT"],
        "MISCChannelCount": counts["MISC"],
        "TrackedPointsCount": rec.layout.n_channels,
        "MissingValues": "n/a",
    }
    write_json(files["motion.json"], sidecar)
    written = [files[k] for k in ("motion.tsv", "channels.tsv", "channels.json", "motion.json")]
    if write_events(files["events.tsv"], files["events.json"], rec.info, sidecar["RecordingDuration"]):
        written += [files["events.tsv"], files["events.json"]]
    audio = rec.audio if rec.audio is not None and rec.audio_rate_hz else None
    if audio is not None and rec.audio_rate_hz:
        write_wav(files["audio.wav"], audio, rec.audio_rate_hz, lossless_subtype(audio))
        written.append(files["audio.wav"])
    else:  # an older recording's audio must not pass for this one's
        files["audio.wav"].unlink(missing_ok=True)
    write_json(files["emacap.json"], {
        "format": _FORMAT, "format_version": 1, "tool": tool_name(),
        "rate_hz": float(rec.rate_hz), "first_seq": int(fr.seq[0]) if len(fr) else 0,
        "layout": rec.layout.to_dict(), "info": rec.info.to_dict(),
        "audio": None if audio is None else {
            "file": files["audio.wav"].name, "rate_hz": rec.audio_rate_hz,
            "channels": int(audio.shape[1])},
        "metadata": rec.metadata,
    })  # fmt: skip
    written.append(files["emacap.json"])
    return written


def _channels_sidecar(rec: Recording) -> dict[str, Any]:
    """``_channels.json``: what the ``role`` and ``reference_frame`` columns mean."""
    frame = rec.info.frame
    level: dict[str, Any] = {"Description": _FRAME_TEXT[frame]}
    if frame in _SPATIAL_AXES:
        level.update(SpatialAxes=_SPATIAL_AXES[frame], RotationRule="right-hand")
    return {
        "reference_frame": {"Description": "the coordinate frame of the positions (emacap's "
                                           "CoordinateFrame)", "Levels": {frame.value: level}},
        "role": {"Description": "what the sensor is glued to (emacap's ChannelRole)",
                 "Levels": {r.value: _ROLE_TEXT[r] for r in ChannelRole}},
    }  # fmt: skip


# --- reading ---------------------------------------------------------------------


@dataclass
class _Columns:
    """Which motion.tsv column holds what, per tracked point (sensor)."""

    names: list[str] = field(default_factory=list)
    placement: dict[str, str] = field(default_factory=dict)
    role: dict[str, str] = field(default_factory=dict)
    frame: set[str] = field(default_factory=set)
    index: dict[tuple[str, str], tuple[int, float]] = field(default_factory=dict)  # (point, field)
    ignored: list[str] = field(default_factory=list)


def _channels(path: Path) -> tuple[int, _Columns]:
    header, rows = read_tsv_table(path)
    missing = [c for c in _REQUIRED_COLUMNS if c not in header]
    if missing:
        raise FormatError(f"no column {', '.join(missing)} (BIDS motion needs "
                          f"{', '.join(_REQUIRED_COLUMNS)})", path)  # fmt: skip
    col = {c: header.index(c) for c in header}
    out = _Columns()
    by_component = {"x": "x", "y": "y", "z": "z"}
    for lineno, r in enumerate(rows, start=2):
        name, comp, typ = r[col["name"]], r[col["component"]], r[col["type"]].upper()
        point, units = r[col["tracked_point"]], r[col["units"]]
        fld = None
        if typ == "POS" and comp in by_component:
            fld, scale = by_component[comp], _TO_MM.get(units)
        elif typ == "ORNT" and name.endswith(("_phi", "_theta")):
            fld, scale = name.rsplit("_", 1)[1], _TO_DEG.get(units)
        elif typ == "MISC" and name.endswith(("_rms", "_extra")):
            fld, scale = name.rsplit("_", 1)[1], 1.0
        if fld is None:
            out.ignored.append(name)
            continue
        if scale is None:
            raise FormatError(f"line {lineno}: channel {name}: units {units!r} "
                              f"(expected {'mm, cm or m' if typ == 'POS' else 'deg or rad'})", path)  # fmt: skip
        if (point, fld) in out.index:
            raise FormatError(f"line {lineno}: a second {typ} {fld} channel of {point}", path)
        if point not in out.names:
            out.names.append(point)
        out.index[(point, fld)] = (lineno - 2, scale)
        for key, into in (("placement", out.placement), ("role", out.role)):
            if key in col and r[col[key]] != "n/a":
                into[point] = r[col[key]]
        if "reference_frame" in col and typ == "POS":
            out.frame.add(r[col["reference_frame"]])
    for point in out.names:
        lacking = [a for a in "xyz" if (point, a) not in out.index]
        if lacking:
            raise FormatError(f"tracked point {point}: no POS channel for {', '.join(lacking)}", path)
    if not out.names:
        raise FormatError("no POS channels (x, y, z of a tracked point)", path)
    return len(rows), out


def _sidecar(files: dict[str, Path]) -> dict[str, Any]:
    path = files["motion.json"]
    if not path.is_file():
        raise FormatError("missing (every _motion.tsv needs its _motion.json)", path)
    d = read_json(path)
    if not isinstance(d, dict):
        raise FormatError("not a JSON object", path)
    rate = d.get("SamplingFrequency")
    if isinstance(rate, bool) or not isinstance(rate, (int, float)):
        raise FormatError(f"SamplingFrequency {rate!r} is not a number of Hz", path)
    check_rate(float(rate), path)
    return d


def read_motion(path: PathLike, *, lenient: bool = False) -> Recording:
    """Read one BIDS motion recording (its ``*_motion.tsv`` and sidecars).

    Positions come back in mm in the frame the files name, angles in degrees;
    written by emacap, every value has its original bits and the layout and
    ``info`` are the ones written (from ``_emacap.json``). Other motion files give
    a layout from the tracked points (role from a ``role`` column, description
    from ``placement``); orientation other than emacap's ``_phi``/``_theta``
    channels, and channel types other than ``POS``, are left out with a warning.

    Raises
    ------
    FormatError
        A sidecar missing or malformed, a line of the motion.tsv with another number
        of columns than ``_channels.tsv`` lists (naming the file and line), a
        value that is no number, implausible positions (unless ``lenient``).
    """
    p = Path(path)
    files = motion_files(p)
    try:
        BidsName.parse(p.name)
    except UsageError as e:  # the caller's parameter when writing, the file's fault here
        raise FormatError(str(e).removeprefix("path: "), p) from None
    if not p.is_file():
        raise FormatError("missing", p)
    if not files["channels.tsv"].is_file():
        raise FormatError(f"missing {files['channels.tsv'].name} (its channels)", p)
    n_cols, cols = _channels(files["channels.tsv"])
    meta = _sidecar(files)
    em = _emacap(files["emacap.json"])
    rate = float(em["rate_hz"]) if em else float(meta["SamplingFrequency"])
    data = _read_values(p, n_cols)
    n, ch = len(data), len(cols.names)
    pos = np.full((n, ch, 7), 0.0, np.float64)
    pos[:, :, 3:5] = np.nan
    for (point, fld), (column, scale) in cols.index.items():
        v = data[:, column]
        pos[:, cols.names.index(point), ("x", "y", "z", "phi", "theta", "rms", "extra").index(fld)] = (
            v if scale == 1.0 else v * scale)  # fmt: skip
    frames = FrameBlock.from_pos_array(pos.astype(np.float32), rate, em["first_seq"] if em else 0)
    check_positions(frames.positions, p, lenient, lambda f, c, a: None)
    if cols.ignored:
        warnings.warn(f"{p}: channels left out (not EMA positions, angles or rms): "
                      f"{', '.join(cols.ignored[:8])}{' …' if len(cols.ignored) > 8 else ''}",
                      stacklevel=2)  # fmt: skip
    layout, info = _description(em, cols, files["emacap.json"])
    if em is None and files["events.tsv"].is_file():  # another tool's labels, if any
        info = info.replace(**read_events(files["events.tsv"]))
    audio, audio_rate = None, None
    if files["audio.wav"].is_file() and (em is None or em.get("audio") is not None):
        audio, audio_rate = read_wav(files["audio.wav"])
    return Recording(layout, frames, rate, audio, audio_rate, dict(em["metadata"]) if em else {},
                     str(p), info.with_source(str(p), info.provenance.tool or "BIDS motion"))  # fmt: skip


def _read_values(path: Path, n_cols: int) -> np.ndarray:
    """(frames, n_cols) float64 of a motion.tsv."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(f"cannot read: {e}", path) from None
    lines = text.splitlines()
    try:  # the fast path; a malformed file is read again line by line for its message
        if all(line.count("\t") == n_cols - 1 for line in lines):
            flat = [math.nan if c == "n/a" else float(c) for line in lines for c in line.split("\t")]
            return np.array(flat, np.float64).reshape(len(lines), n_cols)
    except ValueError:
        pass
    rows = [parse_floats_line(line, n_cols, path, i) for i, line in enumerate(lines, start=1)]
    return np.array(rows, np.float64).reshape(len(rows), n_cols)


def _emacap(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    d = read_json(path)
    if not isinstance(d, dict) or d.get("format") != _FORMAT:
        raise FormatError(f"not an {_FORMAT} record", path)
    for key in ("rate_hz", "first_seq", "layout", "info"):
        if key not in d:
            raise FormatError(f"no {key!r}", path)
    if not isinstance(d.get("metadata") or {}, dict):
        raise FormatError("'metadata' is not an object", path)
    d["metadata"] = d.get("metadata") or {}
    return d


def _description(em: dict[str, Any] | None, cols: _Columns,
                 source: Path) -> tuple[SensorLayout, RecordingInfo]:  # fmt: skip
    """The layout and info: emacap's record when there is one, else the channels.tsv's."""
    if em is not None:
        layout = SensorLayout.from_dict(em["layout"], str(source))
        if layout.names != cols.names:
            raise FormatError(f"its layout ({', '.join(layout.names)}) is not the channels.tsv's "
                              f"tracked points ({', '.join(cols.names)})", source)  # fmt: skip
        return layout, RecordingInfo.from_dict(em["info"], str(source))
    roles = {r.value for r in ChannelRole}
    channels = tuple(
        Channel(n, ChannelRole(cols.role[n]) if cols.role.get(n) in roles else ChannelRole.ARTICULATOR,
                cols.placement.get(n, ""))
        for n in cols.names)  # fmt: skip
    frames = [f for f in cols.frame if f in {c.value for c in CoordinateFrame}]
    info = RecordingInfo(frame=CoordinateFrame(frames[0])) if len(frames) == 1 and len(cols.frame) == 1 else RecordingInfo()
    return SensorLayout("bids", channels), info
