"""emacap: electromagnetic articulography (EMA) capture.

Data flows devices → sync → calibration → acquisition → export, with the viewer
and the simulators beside them. The public data model lives in
:mod:`emacap.model` and :mod:`emacap.recording_info`; every deliberate error
derives from :class:`emacap.errors.EmaError`.

The four calls most scripts need are here, imported on first use so that
``import emacap`` stays cheap::

    rec = emacap.read_recording("session/0003.pos")      # .pos+.wav, .mat, EST, TSV
    result = emacap.synchronize(rec)                      # EMA seq -> audio sample
    corrected = emacap.head_correct(rec)                  # references at rest
    with emacap.open_device("sim://?seed=1") as dev:      # any device URL
        block = dev.read(timeout=1.0)

``emacap.synchronize`` is :func:`emacap.sync.align.synchronize_recording`, and
``emacap.head_correct`` is :func:`emacap.api.head_correct` (a session
calibration, or the trial's own references): they take and give whole
recordings. The array-level functions of the same names live in their packages.
"""

from typing import TYPE_CHECKING, Any

from .errors import (
    CalibrationError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotAvailableError,
    DeviceTimeoutError,
    EmaError,
    FormatError,
    SessionError,
    SyncError,
    UsageError,
)
from .model import AudioBlock, Channel, ChannelRole, FrameBlock, FrameFlag, Recording, SensorLayout
from .recording_info import CoordinateFrame, RecordingInfo

if TYPE_CHECKING:
    from .api import head_correct, open_device, read_recording, synchronize, write_recording

#: The calls of :mod:`emacap.api`, imported when first used.
_FACADE = ("head_correct", "open_device", "read_recording", "synchronize", "write_recording")


def __getattr__(name: str) -> Any:
    if name in _FACADE:
        from . import api

        value = getattr(api, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'emacap' has no attribute {name!r}")

__version__ = "0.1.0"

__all__ = [
    "AudioBlock",
    "CalibrationError",
    "Channel",
    "ChannelRole",
    "CoordinateFrame",
    "DeviceDisconnectedError",
    "DeviceError",
    "DeviceNotAvailableError",
    "DeviceTimeoutError",
    "EmaError",
    "FormatError",
    "FrameBlock",
    "FrameFlag",
    "Recording",
    "RecordingInfo",
    "SensorLayout",
    "SessionError",
    "SyncError",
    "UsageError",
    "__version__",
    "head_correct",
    "open_device",
    "read_recording",
    "synchronize",
    "write_recording",
]
