"""``EMA1`` over USB bulk endpoints, through pyusb: ``usb://VID:PID[?serial=…]``.

``VID:PID`` are hexadecimal (default ``1209:0001``, so ``usb://`` alone works).
Commands go to bulk OUT endpoint 0x01, frames and messages come from bulk IN
endpoint 0x81. ``serial=`` picks one device by its serial-number string when
several are plugged in. A pyusb backend object can be passed as the ``backend``
keyword (``open_device("usb://1209:0001", backend=SimUsbBackend(...))``), which
is how the tests run the real pyusb code path against a simulated device.
Other options are those of :class:`~emacap.devices.stream.StreamDevice`.
"""

from __future__ import annotations

from typing import Any

from ..errors import DeviceDisconnectedError, DeviceNotAvailableError
from ..protocols.ema1 import USB_EP_IN, USB_EP_OUT
from .stream import StreamDevice
from .url import parse_device_url, parse_vid_pid

__all__ = ["UsbDevice"]

_CHUNK = 1 << 14


class UsbDevice(StreamDevice):
    """An ``EMA1`` device on USB bulk endpoints 0x01 (OUT) and 0x81 (IN)."""

    URL_OPTIONS = (*StreamDevice.STREAM_OPTIONS, "serial")

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        self.vid, self.pid = parse_vid_pid(parse_device_url(url).location.split("/", 1)[0])
        self.serial_number: str | None = self._option("serial", None, str)
        self.backend = options.get("backend")
        self._dev: Any = None

    def _connect(self) -> None:
        try:
            import usb.core
        except ImportError as e:
            raise DeviceNotAvailableError(f"usb backend needs pyusb: {e}") from None
        want = self.serial_number

        def match(dev: Any) -> bool:
            return want is None or _serial_of(dev) == want

        try:
            dev = usb.core.find(idVendor=self.vid, idProduct=self.pid, backend=self.backend,
                                custom_match=match)
        except usb.core.NoBackendError:
            raise DeviceNotAvailableError(
                f"{self.url}: no libusb found (install libusb-1.0)") from None
        except usb.core.USBError as e:
            raise DeviceNotAvailableError(f"{self.url}: cannot enumerate USB devices: {e}") \
                from None
        if dev is None:
            which = f" with serial {want!r}" if want else ""
            raise DeviceNotAvailableError(
                f"{self.url}: no USB device {self.vid:04x}:{self.pid:04x}{which}")
        try:
            dev.set_configuration()
        except usb.core.USBError as e:
            raise DeviceNotAvailableError(f"{self.url}: cannot configure the device: {e}") \
                from None
        self._dev = dev

    def _disconnect(self) -> None:
        if self._dev is not None:
            import usb.util

            try:
                usb.util.dispose_resources(self._dev)
            except Exception:  # noqa: BLE001 - a vanished device may fail to release
                pass
            self._dev = None

    def _send(self, data: bytes) -> None:
        import usb.core

        try:
            self._live(self._dev).write(USB_EP_OUT, data, int(self.timeout * 1000))
        except usb.core.USBError as e:
            raise DeviceDisconnectedError(f"bulk OUT failed: {e}") from None

    def _recv(self, timeout: float) -> bytes:
        import usb.core

        try:
            return bytes(self._live(self._dev).read(USB_EP_IN, _CHUNK, max(1, int(timeout * 1000))))
        except usb.core.USBTimeoutError:
            return b""
        except usb.core.USBError as e:
            raise DeviceDisconnectedError(f"bulk IN failed: {e}") from None


def _serial_of(dev: Any) -> str | None:
    try:
        return dev.serial_number
    except Exception:  # noqa: BLE001 - a device without string access has no usable serial
        return None
