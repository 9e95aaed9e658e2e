"""emacap.viewer.scene: the numbers the interactive views draw (no Qt)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from emacap.calibration import qa_report
from emacap.model import Channel, ChannelRole, FrameBlock, Recording, SensorLayout
from emacap.viewer.scene import (
    SensorGroups,
    catmull_rom,
    level_dbfs,
    speech_channel,
    status_from_qa,
)

coords = st.floats(-100, 100, allow_nan=False, width=32)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(2, 6), st.just(2)), elements=coords),
       st.integers(2, 20))  # fmt: skip
def test_the_contour_passes_through_every_sensor_in_order(points, samples):
    # sensors closer than 0.5 mm are not told apart by the view anyway
    d = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if (d < 0.5).any():
        return
    curve = catmull_rom(points, samples)
    for k, p in enumerate(points):
        np.testing.assert_allclose(curve[k * samples], p, atol=1e-9)
    assert np.isfinite(curve).all()
    # centripetal knots: no excursion far beyond the sensors' spread
    span = np.ptp(points, axis=0).max()
    lo, hi = points.min(axis=0) - span, points.max(axis=0) + span
    assert ((curve >= lo) & (curve <= hi)).all()


def test_untracked_sensors_are_left_out_of_the_contour():
    pts = np.array([[-60.0, 5.0], [np.nan, np.nan], [-20.0, -5.0]])
    curve = catmull_rom(pts, 8)
    assert np.isfinite(curve).all()
    np.testing.assert_allclose(curve[[0, -1]], pts[[0, 2]])
    assert len(catmull_rom(pts[1:2])) == 0


def test_groups_follow_lab_aliases_and_keep_unknown_names_as_their_own_labels():
    layout = SensorLayout("x", (Channel("TR"), Channel("tb"), Channel("TT"), Channel("UL"),
                                Channel("ML"), Channel("LL"), Channel("JAWL"), Channel("JAW"),
                                Channel("REF", ChannelRole.REFERENCE), Channel("wand"),
                                Channel("Ch11", ChannelRole.UNUSED)))  # fmt: skip
    g = SensorGroups.of(layout)
    assert g.tongue == (0, 1, 2)  # TR is the tongue dorsum: posterior first
    assert g.lips == (3, 4, 5) and g.jaw == (6, 7)
    assert g.references == (8,)
    assert 9 in g.drawn and g.labels[9] == "wand"  # unknown: drawn, in no contour
    assert 10 not in g.drawn


def test_status_rows_colour_a_sensor_by_its_dropout(medina_layout):
    n = 500
    rng = np.random.default_rng(1)
    pos = rng.normal(0, 0.2, (n, 16, 3)).astype(np.float32) + np.arange(16)[None, :, None] * 10
    lost = medina_layout.index("TT")
    pos[: n // 5, lost] = np.nan  # 20 %: above the 5 % limit
    pos[:, 13:] = np.nan
    frames = FrameBlock.from_pos_array(np.concatenate(
        [pos, np.zeros((n, 16, 4), np.float32)], axis=2), rate_hz=250)  # fmt: skip
    rec = Recording(medina_layout, frames, 250.0)
    rows = {r.name: r for r in status_from_qa(qa_report(rec))}
    assert rows["TT"].level == "warn" and abs(rows["TT"].dropout_pct - 20.0) < 0.5
    assert rows["TB"].level == "ok"
    assert "Ch14" not in rows  # unused channels are not listed


def test_level_and_speech_channel():
    assert level_dbfs(np.array([0.0, -0.5, 0.25])) == 20 * np.log10(0.5)
    assert level_dbfs(np.zeros(4)) == float("-inf")
    assert speech_channel(2, 0) == 1 and speech_channel(2, 1) == 0 and speech_channel(1, None) == 0
