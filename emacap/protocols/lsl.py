"""The EMA stream convention for Lab Streaming Layer, ``EMA-LSL-2``.

The convention (``docs/devices.md``, ``docs/live.md``) that
:mod:`emacap.acquisition.lsl_outlet` publishes and :mod:`emacap.devices.lsl`
reads. It follows the XDF MoCap meta-data conventions
(https://github.com/sccn/xdf/wiki/MoCap-Meta-Data), so LabRecorder and XDF
readers see EMA as motion capture:

* type ``MoCap``, channel format float32, nominal rate = the frame rate (Hz);
* ``sensors × 7`` channels, sensor-major like one ``.pos`` sample: for each
  sensor ``x y z`` (mm), ``phi theta`` (degrees), ``rms``, ``extra``;
* per channel in ``desc/channels/channel``: ``label`` ``{sensor}_{field}``
  (``TT_x``, ``TT_phi`` …), ``marker`` (the sensor), ``type`` (the MoCap types
  ``PositionX/Y/Z``; the coil's azimuth ``phi`` and elevation ``theta`` as
  ``OrientationH`` and ``OrientationP``, heading and pitch, the MoCap Euler
  types closest to a 5-DOF coil axis; ``RMS`` and ``Extra``, which MoCap has
  no type for) and ``unit`` (``millimeters``, ``degrees``);
* ``desc/emacap``: ``convention`` = ``EMA-LSL-1``, ``fields``, and
  ``sensors/sensor`` = the sensor names in order;
* a sample's LSL timestamp is the sampling instant on the outlet's
  ``local_clock()``.

Sensor names are read back from ``desc/emacap/sensors``, else from the channel
labels, else ``Ch1 …`` (:func:`sensor_names_from_xml`).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import Any

from ..errors import DeviceNotAvailableError, UsageError
from ..model import POS_FIELDS

__all__ = [
    "STREAM_TYPE",
    "STREAM_TYPES",
    "CONVENTION",
    "channel_labels",
    "make_stream_info",
    "sensor_names_from_xml",
    "require_pylsl",
]

STREAM_TYPE = "MoCap"
CONVENTION = "EMA-LSL-2"
#: stream types an inlet takes without a warning; ``EMA`` is the type of ``EMA-LSL-1``
STREAM_TYPES = (STREAM_TYPE, "EMA")
_UNITS = {"x": "millimeters", "y": "millimeters", "z": "millimeters",
          "phi": "degrees", "theta": "degrees", "rms": "", "extra": ""}
_TYPES = {"x": "PositionX", "y": "PositionY", "z": "PositionZ",
          "phi": "OrientationH", "theta": "OrientationP", "rms": "RMS", "extra": "Extra"}


def require_pylsl() -> Any:
    """pylsl, or DeviceNotAvailableError if it or its bundled liblsl cannot load."""
    try:
        import pylsl
    except (ImportError, RuntimeError, OSError) as e:
        raise DeviceNotAvailableError(f"lsl:// needs pylsl with liblsl: {e}") from None
    _quiet_default_config(pylsl)
    return pylsl


#: where liblsl looks for its configuration, besides $LSLAPICFG
_LSL_CONFIGS = ("lsl_api.cfg", "~/lsl_api/lsl_api.cfg", "/etc/lsl_api/lsl_api.cfg")


def _quiet_default_config(pylsl: Any) -> None:
    """Without any liblsl configuration, log only warnings and errors.

    liblsl's default configuration prints an INFO line to stderr when it loads,
    which would turn the CLI's one-line error messages into two lines. A user's
    own configuration file (or ``$LSLAPICFG``) is left alone. This only takes
    effect before liblsl's first use in the process.
    """
    if os.environ.get("LSLAPICFG") or any(os.path.exists(os.path.expanduser(p))
                                          for p in _LSL_CONFIGS):
        return
    setter = getattr(pylsl, "set_config_content", None)
    if setter is not None:
        try:
            setter("[log]\nlevel = -1\n")
        except Exception:  # noqa: BLE001 - an older liblsl without it: keep its default
            pass


def channel_labels(sensor_names: Sequence[str]) -> list[str]:
    """``{sensor}_{field}`` for every sensor and ``.pos`` field, in stream order."""
    return [f"{s}_{f}" for s in sensor_names for f in POS_FIELDS]


def make_stream_info(
    name: str,
    sensor_names: Sequence[str],
    rate_hz: float,
    source_id: str = "",
    model: str = "emacap",
) -> Any:
    """A ``pylsl.StreamInfo`` following the convention (see the module docstring)."""
    pylsl = require_pylsl()
    if not sensor_names:
        raise UsageError("LSL stream: needs at least one sensor name")
    info = pylsl.StreamInfo(name, STREAM_TYPE, 7 * len(sensor_names), float(rate_hz),
                            pylsl.cf_float32, source_id or name)
    desc = info.desc()
    chans = desc.append_child("channels")
    for s in sensor_names:
        for f in POS_FIELDS:
            ch = chans.append_child("channel")
            ch.append_child_value("label", f"{s}_{f}")
            ch.append_child_value("marker", s)
            ch.append_child_value("type", _TYPES[f])
            ch.append_child_value("unit", _UNITS[f])
    acq = desc.append_child("acquisition")
    acq.append_child_value("manufacturer", "emacap")
    acq.append_child_value("model", model)
    em = desc.append_child("emacap")
    em.append_child_value("convention", CONVENTION)
    em.append_child_value("fields", " ".join(POS_FIELDS))
    sens = em.append_child("sensors")
    for s in sensor_names:
        sens.append_child_value("sensor", s)
    return info


def sensor_names_from_xml(xml_text: str, n_sensors: int) -> list[str]:
    """Sensor names of a stream's info XML, by the rules in the module docstring."""
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError:
        root = ET.Element("info")
    names = [(e.text or "").strip() for e in root.iterfind("desc/emacap/sensors/sensor")]
    if len(names) == n_sensors and all(names):
        return names
    labels = [(e.text or "").strip() for e in root.iterfind("desc/channels/channel/label")]
    if len(labels) == 7 * n_sensors:
        stems = [lab.rsplit("_", 1)[0] for lab in labels[::7]]
        if all(stems) and len(set(stems)) == n_sensors:
            return stems
    return [f"Ch{i + 1}" for i in range(n_sensors)]
