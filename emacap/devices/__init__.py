"""Device adapters: every connection (serial, TCP, USB, NDI Wave, replay, LSL,
sim) yields :class:`~emacap.model.FrameBlock` s through :class:`Device`; audio
capture yields :class:`~emacap.model.AudioBlock` s.

Open a device by URL with :func:`open_device`; see :mod:`emacap.devices.registry`
for the URL formats.
"""

from .base import Device, DeviceInfo, DeviceStats
from .registry import BACKENDS, open_device
from .url import DeviceURL, parse_device_url

__all__ = ["BACKENDS", "Device", "DeviceInfo", "DeviceStats", "DeviceURL", "open_device",
           "parse_device_url"]
