"""Bad input of issue 10: a file whose sensor names the viewer does not know is still
shown, every sensor a labelled dot where the data puts it, none in a contour."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from emacap.formats import read_recording, write_recording
from emacap.model import Channel, FrameBlock, Recording, SensorLayout
from emacap.viewer.qtapp import application
from emacap.viewer.replay import ReplayWindow
from emacap.viewer.sources import open_source


def test_unknown_names_are_drawn_with_their_own_labels(qtbot, tmp_path: Path) -> None:
    names = ["coil_a", "wand", "Sensor 7"]
    layout = SensorLayout("lab", tuple(Channel(n) for n in names))
    rng = np.random.default_rng(4)
    pos = rng.normal(0, 15, (100, 3, 7)).astype(np.float32)
    write_recording(tmp_path / "odd.pos", Recording(layout, FrameBlock.from_pos_array(pos), 250.0))
    assert read_recording(tmp_path / "odd.pos").layout.names == names
    application(offscreen=True)
    win = ReplayWindow(open_source(tmp_path / "odd.pos", reader=read_recording))
    qtbot.addWidget(win)
    assert win.error is None, win.error
    assert "device frame (not head-corrected: 0 reference sensors" in win.details.text()
    win.set_index(60)
    assert [lab.toPlainText() for lab in win.panel.mid.labels] == names
    xs, ys = win.panel.mid.dots.getData()
    np.testing.assert_allclose(np.column_stack([xs, ys]), pos[60][:, [0, 2]], atol=1e-4)
    assert len(win.panel.mid.tongue.getData()[0] or []) == 0  # no TD/TB/TT: no contour
