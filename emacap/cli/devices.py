"""``emacap devices``: what can be recorded from on this machine.

Lists sound cards (through :func:`emacap.devices.audio.list_audio_devices`),
serial ports with their USB VID:PID (pyserial's ``list_ports``), and USB devices
with the ``EMA1`` vendor ID 0x1209 (pyusb). A missing library (PortAudio,
libusb) is reported in its section; it never stops the others.
"""

from __future__ import annotations

import argparse
from typing import Any

NAME = "devices"


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        NAME,
        help="list sound cards, serial ports and EMA1 USB devices",
        description="List the sound cards (for --audio), the serial ports with their USB "
        "VID:PID, and the USB devices with vendor ID 0x1209 (EMA1), with the device URL "
        "to open each. Sections whose library is missing say so instead.",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)


def audio_devices() -> dict[str, Any]:
    """``{"devices": [...]}``, or ``{"error": why}`` when audio capture is unavailable."""
    try:
        from ..devices.audio import list_audio_devices

        return {"devices": [dict(d) for d in list_audio_devices()]}
    except Exception as e:  # noqa: BLE001 - PortAudio missing or broken: report, never crash
        return {"error": f"{type(e).__name__}: {e}"}


def serial_ports() -> dict[str, Any]:
    """Serial ports with USB VID:PID where known, and their ``serial://`` URLs."""
    try:
        from serial.tools import list_ports

        ports = sorted(list_ports.comports(), key=lambda p: p.device)
    except Exception as e:  # noqa: BLE001 - a broken enumeration must not stop the listing
        return {"error": f"{type(e).__name__}: {e}"}
    out = []
    for p in ports:
        usb_id = f"{p.vid:04x}:{p.pid:04x}" if p.vid is not None and p.pid is not None else None
        out.append({"device": p.device, "url": f"serial://{p.device}", "usb": usb_id,
                    "serial_number": p.serial_number, "description": p.description})
    return {"ports": out}


def usb_devices(backend: Any = None, vid: int | None = None) -> dict[str, Any]:
    """USB devices with vendor ID ``vid`` (default 0x1209) and their ``usb://`` URLs."""
    from ..protocols.ema1 import USB_VID

    vid = USB_VID if vid is None else vid
    try:
        import usb.core

        found = list(usb.core.find(find_all=True, idVendor=vid, backend=backend) or [])
    except ImportError as e:
        return {"error": f"pyusb is not installed ({e})"}
    except usb.core.NoBackendError:
        return {"error": "no libusb backend found (install libusb-1.0)"}
    except Exception as e:  # noqa: BLE001 - no permission, broken bus: report it
        return {"error": f"{type(e).__name__}: {e}"}
    out = []
    for d in found:
        ident = f"{d.idVendor:04x}:{d.idProduct:04x}"
        serial = _string(d, "serial_number")
        url = f"usb://{ident}" + (f"?serial={serial}" if serial else "")
        out.append({"usb": ident, "url": url, "serial_number": serial,
                    "product": _string(d, "product"), "bus": d.bus, "address": d.address})
    return {"vendor_id": f"{vid:04x}", "devices": out}


def _string(dev: Any, attr: str) -> str | None:
    try:
        return getattr(dev, attr)
    except Exception:  # noqa: BLE001 - string descriptors need permissions we may not have
        return None


def run(args: argparse.Namespace) -> int:
    from .common import print_json

    listing = {"audio": audio_devices(), "serial": serial_ports(), "usb": usb_devices()}
    if args.json:
        print_json(listing)
        return 0
    _print_section("audio devices (* = default input; --audio takes the index or name)",
                   listing["audio"], "devices", _audio_line)
    _print_section("serial ports (URL, USB VID:PID, description)", listing["serial"], "ports",
                   _serial_line)
    _print_section(f"USB devices (vendor {listing['usb'].get('vendor_id', '1209')})",
                   listing["usb"], "devices",
                   lambda d: f"{d['url']:<36} {d['product'] or ''}")
    return 0


def _serial_line(p: dict[str, Any]) -> str:
    serial = f", serial {p['serial_number']}" if p.get("serial_number") else ""
    return f"{p['url']:<28} {p['usb'] or '-':<10} {p['description'] or ''}{serial}"


def _audio_line(d: dict[str, Any]) -> str:
    mark = "*" if d.get("default_input") else " "
    api = f" [{d['hostapi']}]" if d.get("hostapi") else ""
    return (f"{mark}{d.get('index', '')!s:>3}  {d.get('name', '?')}{api}  "
            f"({d.get('max_input_channels', 0)} in, {d.get('max_output_channels', 0)} out)")


def _print_section(title: str, section: dict[str, Any], key: str, line: Any) -> None:
    print(f"{title}:")
    if "error" in section:
        print(f"  not available: {section['error']}")
    elif not section[key]:
        print("  none found")
    else:
        for item in section[key]:
            print("  " + line(item))
