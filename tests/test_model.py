import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from emacap.errors import FormatError, UsageError
from emacap.model import AudioBlock, ChannelRole, FrameBlock, SensorLayout


def test_medina_layout(medina_layout):
    lay = medina_layout
    assert lay.n_channels == 16
    assert [lay.channels[i].name for i in lay.articulators] == [
        "TD", "TB", "BR", "BL", "TT", "UL", "LC", "LL", "LI", "LJ"]
    assert [lay.channels[i].name for i in lay.references] == ["UI", "LMA", "RMA"]
    # One base in the API: integers are 0-based; "Ch11" is the device's own (1-based) label.
    assert lay.index("tt") == 4 and lay.index("Ch11") == 10 and lay.index(10) == 10
    assert lay.index(np.int64(0)) == 0
    with pytest.raises(UsageError, match="out of range 0..15"):
        lay.index(16)
    with pytest.raises(UsageError, match="no channel '11'"):
        lay.index("11")  # a digit string is command-line text, not an index
    # Command-line text: 1-based numbers, names, ChN.
    assert lay.parse_channel("11") == 10 and lay.parse_channel("TT") == 4
    with pytest.raises(UsageError, match="out of range 1..16"):
        lay.parse_channel("17")
    with pytest.raises(UsageError, match="no channel"):
        lay.index("XX")


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_layout_round_trip(tmp_path, medina_layout, suffix):
    p = tmp_path / f"layout{suffix}"
    medina_layout.save(p)
    assert SensorLayout.load(p) == medina_layout


def test_layout_bad_files(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{nope")
    with pytest.raises(FormatError, match="bad.json"):
        SensorLayout.load(p)
    p.write_text(json.dumps({"channels": [{"name": "A", "role": "bogus"}]}))
    with pytest.raises(FormatError, match=r"bad.json: channel entry 1 \(channel 1\): unknown role 'bogus'"):
        SensorLayout.load(p)
    p.write_text(json.dumps({"channels": [{"name": "A"}, {"name": "A"}]}))
    with pytest.raises(FormatError, match="bad.json: .*duplicate"):
        SensorLayout.load(p)


@given(st.lists(st.sampled_from(list(ChannelRole)), min_size=1, max_size=20),
       st.text(st.characters(exclude_categories=["Cs"]), max_size=20))
def test_layout_toml_round_trip_any_text(roles, desc):
    from emacap.model import Channel

    lay = SensorLayout("x", tuple(Channel(f"S{i}", r, desc) for i, r in enumerate(roles)), desc)
    from emacap.sensors import _parse_toml

    assert SensorLayout.from_dict(_parse_toml(lay.to_toml(), "t")) == lay


def test_frameblock_views_and_round_trip():
    data = np.arange(5 * 3 * 7, dtype=np.float32).reshape(5, 3, 7)
    fb = FrameBlock.from_pos_array(data, rate_hz=250)
    assert np.shares_memory(fb.positions, data)
    assert fb.device_time_ns[1] == 4_000_000
    np.testing.assert_array_equal(fb.to_pos_array(), data)
    sub = fb[1:3]
    assert len(sub) == 2 and sub.seq.tolist() == [1, 2]
    both = FrameBlock.concat([fb[:2], fb[3:]])
    assert both.gaps().tolist() == [2]
    assert fb.select_channels([2, 0]).positions.shape == (5, 2, 3)
    with pytest.raises(UsageError, match="rms"):
        FrameBlock(fb.seq, fb.device_time_ns, fb.host_time_ns, fb.positions, fb.angles,
                   fb.rms[:, :2], fb.flags)


def test_audioblock():
    b = AudioBlock(480, np.zeros(480), 48000.0)
    assert b.n_channels == 1 and b.end_sample == 960
