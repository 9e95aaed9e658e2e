"""Vendor libraries are imported lazily: a missing one breaks only its own backend.

A library is made missing by putting ``None`` in ``sys.modules`` under its name,
which makes every ``import`` of it raise ImportError, as an uninstalled package does.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from emacap.cli.main import main
from emacap.devices import open_device
from emacap.devices.registry import BACKENDS, backend_class
from emacap.errors import DeviceNotAvailableError
from emacap.simulators import EmaSimulator, SimConfig
from emacap.simulators.servers import TcpServer


def _hide(monkeypatch, *names):
    for name in names:
        monkeypatch.setitem(sys.modules, name, None)


def _tcp_still_works():
    with TcpServer(EmaSimulator(SimConfig(seed=1, keep_truth=False)), port=0) as server:
        with open_device(server.url) as dev:
            assert dev.read(timeout=2.0) is not None


def test_importing_the_backends_imports_no_vendor_library():
    code = (
        "import sys\n"
        "from emacap.devices import registry, sim, tcp, serial, usb, ndiwave, replay, lsl, audio\n"
        "print([m for m in ('usb', 'pylsl', 'sounddevice', 'serial') if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_missing_pyusb_breaks_only_usb(monkeypatch):
    _hide(monkeypatch, "usb", "usb.core", "usb.util")
    with pytest.raises(DeviceNotAvailableError, match="usb backend needs pyusb"):
        open_device("usb://1209:0001")
    _tcp_still_works()


def test_missing_pyserial_breaks_only_serial(monkeypatch):
    _hide(monkeypatch, "serial")
    with pytest.raises(DeviceNotAvailableError, match="serial backend needs pyserial"):
        open_device("serial:///dev/ttyUSB0")
    _tcp_still_works()


def test_missing_pylsl_breaks_only_lsl(monkeypatch):
    _hide(monkeypatch, "pylsl", "pylsl.util")
    with pytest.raises(DeviceNotAvailableError, match="lsl:// needs pylsl"):
        open_device("lsl://emacap-nothing?timeout=0.1")
    _tcp_still_works()


def test_missing_sounddevice_breaks_only_audio(monkeypatch, tmp_path, capsys):
    _hide(monkeypatch, "sounddevice")
    from emacap.devices.audio import AudioCapture, list_audio_devices

    with pytest.raises(DeviceNotAvailableError, match="needs sounddevice"):
        list_audio_devices()
    with pytest.raises(DeviceNotAvailableError, match="needs sounddevice"):
        AudioCapture(None).start()
    # The CLI: capture with --wav fails in one line; devices still lists the rest.
    rc = main(["capture", "--device", "sim://?realtime=0", "--frames", "5",
               "--out", str(tmp_path / "x.pos"), "--wav", str(tmp_path / "x.wav")])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "needs sounddevice" in err
    assert main(["devices", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert "needs sounddevice" in listing["audio"]["error"] and "ports" in listing["serial"]
    _tcp_still_works()


def test_a_backend_module_that_cannot_import_is_not_available(monkeypatch):
    monkeypatch.setitem(BACKENDS, "vendorx", ("emacap.devices._no_such_vendor_module", "X"))
    with pytest.raises(DeviceNotAvailableError, match=r"vendorx:// backend is not available"):
        backend_class("vendorx")
    _tcp_still_works()
