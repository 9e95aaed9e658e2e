"""Choosing a backend by URL (after python-can's lazy ``BACKENDS`` table).

======================================  ==========================================
URL                                     backend
======================================  ==========================================
``sim://?seed=1&rate=250``              the simulator, in process
``serial:///dev/ttyUSB0?baud=3000000``  EMA1 over a serial line (pyserial)
``socket://host:port``, ``loop://``     any other pyserial URL, EMA1 framing
``tcp://host:7501``                     EMA1 over TCP
``usb://1209:0001?serial=…``            EMA1 over USB bulk endpoints (pyusb)
``ndiwave://host:3030``                 NDI Wave real-time server (RTC3D)
``cs5://host:30303?channels=16``        Carstens cs5recorder real-time interface (AG501)
``replay://path/to/0001.pos``           a recorded file played as if live
``follow://path/to/0001.pos``           a ``.pos`` file (or a folder's ``NNNN.pos``) still
                                        being written by another program
``lsl://stream-name``                   an EMA stream from a Lab Streaming Layer outlet
======================================  ==========================================

Only the module of the chosen backend is imported, so a missing vendor library
breaks only that backend, with :class:`~emacap.errors.DeviceNotAvailableError`.
Other packages add backends through the ``emacap.devices`` entry-point group
(name = URL scheme, value = ``module:Class``).
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

from ..errors import DeviceNotAvailableError, UsageError
from .base import Device
from .url import parse_device_url

__all__ = ["BACKENDS", "open_device", "backend_class"]

#: scheme → (module, class). Pyserial's own URL schemes map to the serial backend.
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("emacap.devices.sim", "SimDevice"),
    "serial": ("emacap.devices.serial", "SerialDevice"),
    "socket": ("emacap.devices.serial", "SerialDevice"),
    "loop": ("emacap.devices.serial", "SerialDevice"),
    "rfc2217": ("emacap.devices.serial", "SerialDevice"),
    "spy": ("emacap.devices.serial", "SerialDevice"),
    "tcp": ("emacap.devices.tcp", "TcpDevice"),
    "usb": ("emacap.devices.usb", "UsbDevice"),
    "ndiwave": ("emacap.devices.ndiwave", "NdiWaveDevice"),
    "cs5": ("emacap.devices.cs5", "Cs5Device"),
    "replay": ("emacap.devices.replay", "ReplayDevice"),
    "follow": ("emacap.devices.follow", "FollowDevice"),
    "lsl": ("emacap.devices.lsl", "LslDevice"),
}


def _plugin_backends() -> dict[str, str]:
    try:
        return {ep.name: ep.value for ep in entry_points(group="emacap.devices")}
    except Exception:  # noqa: BLE001 - a broken plugin must not break built-in backends
        return {}


def backend_class(scheme: str) -> type[Device]:
    """The Device subclass for a URL scheme, importing its module only now."""
    if scheme in BACKENDS:
        module_name, class_name = BACKENDS[scheme]
    else:
        plugins = _plugin_backends()
        if scheme not in plugins:
            known = sorted(set(BACKENDS) | set(plugins))
            raise UsageError(f"unknown device scheme {scheme!r}:// (known: {', '.join(known)})")
        module_name, _, class_name = plugins[scheme].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise DeviceNotAvailableError(
            f"{scheme}:// backend is not available: {e} (install the library it needs)"
        ) from None
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, Device)):
        raise DeviceNotAvailableError(f"{scheme}:// backend {module_name}.{class_name} not found")
    return cls


def open_device(url: str, **options: Any) -> Device:
    """Create the backend for ``url`` and open it. Keyword options override URL options."""
    parsed = parse_device_url(url)
    cls = backend_class(parsed.scheme)
    device = cls(url, **options)
    return device.open()
