"""The live status table updates its cells in place (the live view's 5 Hz text):
what it shows is the newest rows, and its columns fit a longer note or more rows."""

from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

from emacap.viewer.qtapp import application  # noqa: E402
from emacap.viewer.scene import StatusRow  # noqa: E402
from emacap.viewer.widgets import LEVEL_COLORS, StatusTable  # noqa: E402


def _shown(table: StatusTable) -> list[list[str]]:
    return [[table.item(i, j).text() for j in range(table.columnCount())] for i in range(table.rowCount())]


def test_rows_replaced_in_place_and_columns_fit() -> None:
    application(offscreen=True)
    table = StatusTable()
    table.resize(600, 300)
    table.show()
    table.set_rows([StatusRow("TT", "tongue", 0.12, 0.0, "ok"), StatusRow("UL", "lip", 0.2, 1.5, "ok")])
    note = "lost for 2.5 s: check the coil's cable and its fixing"
    table.set_rows([StatusRow("TT", "tongue", 3.4, 12.0, "fail", note), StatusRow("UL", "lip", 0.2, 1.5, "ok")])
    assert _shown(table) == [["TT", "tongue", "3.4", "12.0", note], ["UL", "lip", "0.2", "1.5", "ok"]]
    assert table.item(0, 4).background().color().name() == LEVEL_COLORS["fail"]
    assert table.item(1, 4).background().color().name() == LEVEL_COLORS["ok"]
    wide = table.fontMetrics().horizontalAdvance(note)
    assert table.columnWidth(4) >= wide
    # fewer rows, then more under new names: nothing of the old rows stays
    table.set_rows([StatusRow("LL", "lip", float("nan"), 100.0, "fail")])
    assert _shown(table) == [["LL", "lip", "", "100.0", "fail"]]
    table.set_rows([StatusRow("LL", "lip", 0.3, 0.0, "ok"), StatusRow("TB", "tongue", 0.1, 0.0, "warn")])
    assert _shown(table) == [["LL", "lip", "0.3", "0.0", "ok"], ["TB", "tongue", "0.1", "0.0", "warn"]]
    assert table.item(1, 0).background().color().name() == LEVEL_COLORS["warn"]
