"""A simulated USB device as a pyusb backend (``usb.backend.IBackend``).

:class:`SimUsbBackend` enumerates one device (VID:PID ``1209:0001`` by default)
with one vendor-specific interface and two bulk endpoints: OUT 0x01 (host
commands) and IN 0x81 (the ``EMA1`` byte stream). Passing it as
``usb.core.find(..., backend=…)`` runs the real pyusb code path — descriptors,
configuration, string descriptors for the serial number, ``dev.read`` and
``dev.write`` — against it.

The device side (what the simulated firmware does) is :meth:`device_recv`,
:meth:`device_send`, :meth:`detach` and :meth:`attach`;
:class:`emacap.simulators.servers.UsbServer` drives it.
"""

from __future__ import annotations

import errno
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import usb.backend
import usb.core

from ..protocols.ema1 import USB_EP_IN, USB_EP_OUT, USB_PID, USB_VID

__all__ = ["SimUsbBackend"]

_LIBUSB_ERROR_TIMEOUT = -7
_LIBUSB_ERROR_NO_DEVICE = -4
_LIBUSB_ERROR_PIPE = -9
_GET_DESCRIPTOR = 0x06
_DESC_TYPE_STRING = 0x03
_LANGID_EN_US = 0x0409
_MAX_PACKET = 512  # high-speed bulk


@dataclass
class _Descriptor:
    """Plain descriptor fields, as pyusb reads them by attribute."""

    fields: dict[str, Any]
    extra_descriptors: list[int] = field(default_factory=list)

    def __getattr__(self, name: str) -> Any:
        try:
            return self.__dict__["fields"][name]
        except KeyError:
            raise AttributeError(name) from None


class SimUsbBackend(usb.backend.IBackend):
    """One simulated EMA1 USB device; see the module doc.

    Parameters
    ----------
    vid, pid:
        Vendor and product IDs the device enumerates with.
    serial:
        Its serial-number string descriptor.
    fifo_bytes:
        Size of the device's IN FIFO; bytes sent while it is full are dropped
        (and counted in :attr:`overrun_bytes`), as a real device overruns when
        the host stops reading.
    """

    def __init__(self, vid: int = USB_VID, pid: int = USB_PID, serial: str = "SIM-0001",
                 product: str = "emacap EMA1 simulator", manufacturer: str = "emacap",
                 fifo_bytes: int = 1 << 20) -> None:
        super().__init__()
        self.vid, self.pid = vid, pid
        self.strings = {1: manufacturer, 2: product, 3: serial}
        self.fifo_bytes = fifo_bytes
        self.overrun_bytes = 0
        self._attached = True
        self._configured = 0
        self._in = bytearray()
        self._out: deque[bytes] = deque()
        self._cond = threading.Condition()

    # --- device side -----------------------------------------------------
    @property
    def attached(self) -> bool:
        return self._attached

    def detach(self) -> None:
        """Unplug: the host's transfers fail with NO_DEVICE and find() sees nothing."""
        with self._cond:
            self._attached = False
            self._configured = 0
            self._in.clear()
            self._out.clear()
            self._cond.notify_all()

    def attach(self) -> None:
        """Plug back in (fresh, unconfigured)."""
        with self._cond:
            self._attached = True

    def device_send(self, data: bytes) -> None:
        """Queue bytes on the IN endpoint (dropped while unplugged or when the FIFO is full)."""
        with self._cond:
            if not self._attached:
                return
            room = self.fifo_bytes - len(self._in)
            if len(data) > room:
                self.overrun_bytes += len(data) - max(room, 0)
                data = data[: max(room, 0)]
            self._in += data
            self._cond.notify_all()

    def device_recv(self, timeout: float) -> bytes:
        """Command bytes the host wrote to the OUT endpoint (``b""`` after ``timeout`` s)."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._out), timeout)
            data = b"".join(self._out)
            self._out.clear()
            return data

    # --- IBackend: enumeration and descriptors ---------------------------
    def enumerate_devices(self) -> Any:
        return [self] if self._attached else []

    def get_parent(self, dev: Any) -> None:
        return None

    def get_device_descriptor(self, dev: Any) -> _Descriptor:
        return _Descriptor(dict(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
            bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=self.vid, idProduct=self.pid,
            bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=3,
            bNumConfigurations=1, address=1, bus=1, port_number=1, port_numbers=(1,), speed=3))

    def get_configuration_descriptor(self, dev: Any, config: int) -> _Descriptor:
        self._check_index(config)
        return _Descriptor(dict(
            bLength=9, bDescriptorType=2, wTotalLength=9 + 9 + 7 + 7, bNumInterfaces=1,
            bConfigurationValue=1, iConfiguration=0, bmAttributes=0x80, bMaxPower=250))

    def get_interface_descriptor(self, dev: Any, intf: int, alt: int, config: int) -> _Descriptor:
        self._check_index(intf, alt, config)
        return _Descriptor(dict(
            bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
            bNumEndpoints=2, bInterfaceClass=0xFF, bInterfaceSubClass=0, bInterfaceProtocol=0,
            iInterface=0))

    def get_endpoint_descriptor(self, dev: Any, ep: int, intf: int, alt: int,
                                config: int) -> _Descriptor:
        self._check_index(intf, alt, config)
        if ep not in (0, 1):
            raise IndexError("endpoint index out of range")
        return _Descriptor(dict(
            bLength=7, bDescriptorType=5, bEndpointAddress=(USB_EP_OUT, USB_EP_IN)[ep],
            bmAttributes=0x02, wMaxPacketSize=_MAX_PACKET, bInterval=0, bRefresh=0,
            bSynchAddress=0))

    @staticmethod
    def _check_index(*indices: int) -> None:
        if any(i != 0 for i in indices):
            raise IndexError("descriptor index out of range")

    # --- IBackend: handles and configuration -----------------------------
    def open_device(self, dev: Any) -> object:
        self._require_attached()
        return object()

    def close_device(self, dev_handle: Any) -> None:
        pass

    def set_configuration(self, dev_handle: Any, config_value: int) -> None:
        self._require_attached()
        self._configured = config_value

    def get_configuration(self, dev_handle: Any) -> int:
        self._require_attached()
        return self._configured

    def claim_interface(self, dev_handle: Any, intf: int) -> None:
        self._require_attached()

    def release_interface(self, dev_handle: Any, intf: int) -> None:
        pass

    def set_interface_altsetting(self, dev_handle: Any, intf: int, altsetting: int) -> None:
        self._require_attached()

    def clear_halt(self, dev_handle: Any, ep: int) -> None:
        self._require_attached()

    def is_kernel_driver_active(self, dev_handle: Any, intf: int) -> bool:
        return False

    # --- IBackend: transfers ---------------------------------------------
    def bulk_write(self, dev_handle: Any, ep: int, intf: int, data: Any, timeout: int) -> int:
        self._require_attached()
        if ep != USB_EP_OUT:
            raise usb.core.USBError("Pipe error", _LIBUSB_ERROR_PIPE, errno.EPIPE)
        payload = bytes(data)
        with self._cond:
            self._out.append(payload)
            self._cond.notify_all()
        return len(payload)

    def bulk_read(self, dev_handle: Any, ep: int, intf: int, buff: Any, timeout: int) -> int:
        if ep != USB_EP_IN:
            raise usb.core.USBError("Pipe error", _LIBUSB_ERROR_PIPE, errno.EPIPE)
        limit = None if timeout == 0 else time.monotonic() + timeout / 1000  # libusb: 0 = forever
        with self._cond:
            while self._attached and not self._in:
                left = None if limit is None else limit - time.monotonic()
                if left is not None and left <= 0:
                    raise usb.core.USBTimeoutError("Operation timed out", _LIBUSB_ERROR_TIMEOUT,
                                                   errno.ETIMEDOUT)
                self._cond.wait(left)
            self._require_attached()
            n = min(len(buff), len(self._in))
            memoryview(buff).cast("B")[:n] = self._in[:n]
            del self._in[:n]
            return n

    def ctrl_transfer(self, dev_handle: Any, bmRequestType: int, bRequest: int, wValue: int,
                      wIndex: int, data: Any, timeout: int) -> int:
        self._require_attached()
        kind, index = wValue >> 8, wValue & 0xFF
        if bRequest != _GET_DESCRIPTOR or kind != _DESC_TYPE_STRING:
            raise usb.core.USBError("Pipe error", _LIBUSB_ERROR_PIPE, errno.EPIPE)
        if index == 0:
            desc = bytes([4, _DESC_TYPE_STRING]) + _LANGID_EN_US.to_bytes(2, "little")
        elif index in self.strings:
            text = self.strings[index].encode("utf-16-le")
            desc = bytes([2 + len(text), _DESC_TYPE_STRING]) + text
        else:
            raise usb.core.USBError("Pipe error", _LIBUSB_ERROR_PIPE, errno.EPIPE)
        n = min(len(data), len(desc))
        memoryview(data).cast("B")[:n] = desc[:n]
        return n

    def _require_attached(self) -> None:
        if not self._attached:
            raise usb.core.USBError("No such device (it may have been disconnected)",
                                    _LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)
