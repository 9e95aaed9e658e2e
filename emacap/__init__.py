"""emacap: electromagnetic articulography (EMA) capture.

Data flows devices → sync → calibration → acquisition → export, with the viewer
and the simulators beside them. The public data model lives in
:mod:`emacap.model`; every deliberate error derives from
:class:`emacap.errors.EmaError`.
"""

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

__version__ = "0.1.0"

__all__ = [
    "AudioBlock",
    "CalibrationError",
    "Channel",
    "ChannelRole",
    "DeviceDisconnectedError",
    "DeviceError",
    "DeviceNotAvailableError",
    "DeviceTimeoutError",
    "EmaError",
    "FormatError",
    "FrameBlock",
    "FrameFlag",
    "Recording",
    "SensorLayout",
    "SessionError",
    "SyncError",
    "UsageError",
    "__version__",
]
