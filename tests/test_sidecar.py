"""formats.sidecar: the one strict-JSON record writer."""

from __future__ import annotations

import enum
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emacap.errors import FormatError, UsageError
from emacap.formats.sidecar import dumps_json, read_json, to_jsonable, write_json
from emacap.recording_info import CoordinateFrame, Interval, RecordingInfo


class Colour(enum.Enum):
    RED = "red"


def test_numpy_enums_paths_and_nan_become_plain_json(tmp_path: Path) -> None:
    rec = {
        "a": np.arange(3, dtype=np.int16),
        "b": np.float32(1.5),
        "nan": float("nan"),
        "inf": np.inf,
        "frame": CoordinateFrame.OCCLUSAL,
        "c": Colour.RED,
        "p": tmp_path / "x",
        "info": RecordingInfo(text="fünf", words=(Interval(0.1, 0.2, "a"),)),
    }
    p = write_json(tmp_path / "r.json", rec)
    text = p.read_text("utf-8")
    assert "NaN" not in text and "Infinity" not in text and "fünf" in text
    back = read_json(p)
    assert back["a"] == [0, 1, 2] and back["b"] == 1.5 and back["nan"] is None
    assert back["frame"] == "occlusal" and back["c"] == "red" and back["p"] == str(tmp_path / "x")
    assert RecordingInfo.from_dict(back["info"]) == rec["info"]
    assert text.endswith("\n") and not list(tmp_path.glob(".*.tmp"))


def test_overwrite_refused_when_asked_and_directories_refused(tmp_path: Path) -> None:
    write_json(tmp_path / "r.json", {"v": 1})
    with pytest.raises(UsageError, match="r.json: exists"):
        write_json(tmp_path / "r.json", {"v": 2}, overwrite=False)
    assert read_json(tmp_path / "r.json") == {"v": 1}
    with pytest.raises(UsageError, match="is a directory"):
        write_json(tmp_path, {})


def test_a_failed_write_leaves_the_old_record(tmp_path: Path) -> None:
    p = write_json(tmp_path / "r.json", {"v": 1})

    class Boom:
        def to_dict(self) -> dict:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        write_json(p, {"x": Boom()})
    assert read_json(p) == {"v": 1} and os.listdir(tmp_path) == ["r.json"]


@pytest.mark.parametrize(
    ("raw", "match", "offset"),
    [(b'{"a": NaN}', "NaN is not strict JSON", None), (b'{"a": 1,', "not valid JSON", 8),
     (b'{"\xff": 1}', "not UTF-8", 2)],
)  # fmt: skip
def test_read_json_names_the_file_and_offset(tmp_path: Path, raw: bytes, match: str, offset) -> None:
    p = tmp_path / "bad.json"
    p.write_bytes(raw)
    with pytest.raises(FormatError, match=match) as e:
        read_json(p)
    assert e.value.path == str(p) and e.value.offset == offset


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(), kids, max_size=4),
    max_leaves=20,
)


@settings(max_examples=100, deadline=None)
@given(json_values)
def test_anything_plain_round_trips_with_non_finite_as_null(value) -> None:
    def expect(v):  # noqa: ANN001, ANN202
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, list):
            return [expect(x) for x in v]
        if isinstance(v, dict):
            return {k: expect(x) for k, x in v.items()}
        return v

    assert json.loads(dumps_json(value)) == expect(value) == to_jsonable(value)


def test_compact_records_are_one_line_and_read_back_the_same(tmp_path: Path) -> None:
    rec = {"trials": [{"id": i, "nan": float("nan")} for i in range(3)]}
    p = write_json(tmp_path / "m.json", rec, indent=None)
    assert p.read_text("utf-8").count("\n") == 1
    assert read_json(p) == read_json(write_json(tmp_path / "i.json", rec))


def test_flat_depth_indents_the_outer_levels_and_writes_each_deeper_one_on_a_line(
        tmp_path: Path) -> None:  # fmt: skip
    class Kind(str, enum.Enum):
        SPEECH = "speech"

    trials = [{"id": i, "kind": Kind.SPEECH, "qa": {"ok": True, "nan": float("nan")}}
              for i in range(3)]  # fmt: skip
    record = {"format": "x", "notes": [], "trials": trials}
    p = write_json(tmp_path / "m.json", record, flat_depth=2)
    text = p.read_text()
    assert json.loads(text) == json.loads(dumps_json(record))  # the same values as indented
    assert text.splitlines() == [
        "{", '  "format": "x",', '  "notes": [],', '  "trials": [',
        '    {"id": 0, "kind": "speech", "qa": {"ok": true, "nan": null}},',
        '    {"id": 1, "kind": "speech", "qa": {"ok": true, "nan": null}},',
        '    {"id": 2, "kind": "speech", "qa": {"ok": true, "nan": null}}', "  ]", "}"]
