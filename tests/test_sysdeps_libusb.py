"""``make`` installs libusb with the other system packages, so ``usb://`` and
``emacap devices`` find a libusb backend on a machine set up by ``make``."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_installs_libusb_with_the_system_packages() -> None:
    out = subprocess.run(["make", "-n", "sysdeps"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, check=True).stdout  # fmt: skip
    command = [line for line in out.splitlines() if "scripts/sysdeps.sh" in line]
    assert len(command) == 1 and "libusb-1.0-0" in command[0].split(), out


def test_devices_and_usb_find_the_libusb_backend() -> None:
    """After ``make`` (``make sysdeps`` on a machine set up before libusb was added)."""
    run = subprocess.run([sys.executable, "-m", "emacap", "devices"], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert "no libusb backend" not in run.stdout + run.stderr, run.stdout
    from emacap.devices import open_device
    from emacap.errors import DeviceNotAvailableError

    with pytest.raises(DeviceNotAvailableError) as e:  # the backend is there, the device not
        open_device("usb://1209:0001").open()
    assert "no USB device 1209:0001" in str(e.value)
