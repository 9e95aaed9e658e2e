"""RecordingInfo: the typed description every Recording carries."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from emacap.errors import FormatError, UsageError
from emacap.model import FrameBlock, Recording, SensorLayout
from emacap.recording_info import (
    CoordinateFrame,
    Interval,
    MetadataLossWarning,
    RecordingInfo,
    warn_dropped,
)


def test_defaults_steps_and_round_trip() -> None:
    info = RecordingInfo()
    assert info.frame is CoordinateFrame.DEVICE and not info.frame.head_corrected
    out = info.with_source("a.pos").with_step("head_correct", {"refs": [10, 11, 12]})
    assert info.provenance.steps == ()  # immutable: the input is untouched
    assert out.provenance.sources == ("a.pos",)
    (step,) = out.provenance.steps
    assert step.name == "head_correct" and step.tool.startswith("emacap ")
    out = out.replace(frame="occlusal", text="a prompt", words=(Interval(0.0, 0.5, "a"),))
    assert out.frame is CoordinateFrame.OCCLUSAL and out.frame.head_corrected
    assert RecordingInfo.from_dict(out.to_dict()) == out


@pytest.mark.parametrize(
    ("d", "match"),
    [([], "not a JSON object"), ({"frame": "upside-down"}, "unknown coordinate frame"),
     ({"words": [{"start_s": 1, "end_s": 0, "label": "x"}]}, "before start_s"),
     ({"sync": 3}, "sync is not a JSON object"), ({"sync_channel": -1}, "0-based")],
)  # fmt: skip
def test_malformed_info_is_a_format_error_naming_the_source(d, match: str) -> None:
    with pytest.raises(FormatError, match=match) as e:
        RecordingInfo.from_dict(d, source="x.pos")
    assert e.value.path == "x.pos"


def test_wrong_values_name_the_field() -> None:
    with pytest.raises(UsageError, match="RecordingInfo.frame: unknown coordinate frame 'up'"):
        RecordingInfo(frame="up")  # type: ignore[arg-type]
    with pytest.raises(UsageError, match="RecordingInfo.sync_channel"):
        RecordingInfo(sync_channel=True)  # type: ignore[arg-type]


def test_a_recording_refuses_a_layout_that_does_not_fit() -> None:
    fb = FrameBlock.from_pos_array(np.zeros((3, 4, 7), np.float32))
    with pytest.raises(UsageError, match="has 5 channels, the frames have 4"):
        Recording(SensorLayout.generic(5), fb, 250.0)
    rec = Recording(SensorLayout.generic(4), fb, 250.0)
    assert rec.frame is CoordinateFrame.DEVICE


def test_one_warning_names_everything_dropped() -> None:
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        warn_dropped("x.wav", [])
        warn_dropped("x.est", ["the sync record", "", "word labels"])
    assert len(w) == 1 and issubclass(w[0].category, MetadataLossWarning)
    assert str(w[0].message) == "x.est: this format cannot hold the sync record, word labels; not written"
