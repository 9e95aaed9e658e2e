"""emacap view --device URL --palate FILE draws the palate in the live view: the
picture holds many pixels of the palate's colour, and few without the option."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PySide6 import QtGui

from emacap.calibration.palate import PalateTrace
from emacap.cli.main import main
from emacap.viewer.widgets import PALATE_COLOR


def _palate_pixels(png: Path) -> int:
    image = QtGui.QImage(str(png)).convertToFormat(QtGui.QImage.Format.Format_RGB32)
    rgb = np.frombuffer(image.constBits(), np.uint32).reshape(image.height(), -1)[:, : image.width()]
    return int(np.count_nonzero((rgb & 0xFFFFFF) == int(PALATE_COLOR[1:], 16)))


def test_the_live_view_draws_the_palate_it_is_given(tmp_path: Path, capsys) -> None:
    # a zigzag over the whole plane: wherever the view is, the contour crosses it
    x = np.arange(-400.0, 400.0, 2.0)
    z = np.where(np.arange(len(x)) % 2, 400.0, -400.0)
    PalateTrace(np.zeros((0, 3)), np.column_stack([x, z])).save(tmp_path / "palate.json")
    shots = {}
    for name, extra in (("with", ["--palate", str(tmp_path / "palate.json")]), ("without", [])):
        shots[name] = tmp_path / f"{name}.png"
        assert main(["view", "--device", "sim://?seed=3", "--time", "1.0", "--size", "800x600",
                     "--screenshot", str(shots[name]), *extra]) == 0  # fmt: skip
    capsys.readouterr()
    # (text and axes are antialiased through that grey too, a few dozen pixels)
    without, with_palate = _palate_pixels(shots["without"]), _palate_pixels(shots["with"])
    assert with_palate > 10 * max(without, 50), (with_palate, without)
