"""The sensor vocabulary and the one layout rule (emacap.sensors)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from emacap.errors import FormatError, UsageError
from emacap.sensors import (
    SENSORS,
    Channel,
    ChannelRole,
    SensorLayout,
    Side,
    canonical_name,
    decide_layout,
    silent_channels,
)

DOCS = Path(__file__).parent.parent / "docs"


def test_aliases_name_the_same_sensor():
    assert canonical_name("TR") == "TD" and canonical_name("jaw") == "LI"
    assert canonical_name(" REF ") == "UI" and canonical_name("NOSE") == "NAS"
    assert canonical_name("ML") == "LCL" and canonical_name("wand") is None
    assert canonical_name("T3", aliases=["TD"]) == "TD"
    names = [n for s in SENSORS.values() for n in (s.name, *s.aliases)]
    assert len(names) == len(set(names)), "an alias may name one sensor only"


def test_lc_is_the_right_lip_corner_as_in_medina2022():
    assert SENSORS["LC"].side is Side.RIGHT and SENSORS["LCL"].side is Side.LEFT
    medina = SensorLayout.builtin("medina2022")
    lc = medina.channels[medina.index("LC")]
    assert "right" in lc.description and lc.side is Side.RIGHT


def test_a_lab_layout_by_channel_number_with_aliases(tmp_path):
    p = tmp_path / "lab.toml"
    p.write_text(
        'name = "lab"\n'
        '[[channels]]\nchannel = 3\nname = "NOSE"\nrole = "reference"\n'
        '[[channels]]\nchannel = 1\nname = "RM"\nrole = "reference"\n'
        '[[channels]]\nchannel = 2\nname = "LM"\nrole = "reference"\n'
        '[[channels]]\nchannel = 5\nname = "T3"\naliases = ["TD"]\n'
    )
    lay = SensorLayout.load(p)
    assert lay.names == ["RM", "LM", "NOSE", "Ch4", "T3"]
    assert lay.references == [0, 1, 2]
    assert lay.find("TD") == 4 and lay.find("RMA") == 0 and lay.find("UI") is None
    fitted = decide_layout(16, layout=p)
    assert fitted.n_channels == 16 and fitted.names[15] == "Ch16"
    again = tmp_path / "again.toml"
    fitted.save(again)
    assert SensorLayout.load(again) == fitted


@pytest.mark.parametrize(
    "entries, message",
    [
        ([{"channel": 2, "name": "TT"}, {"channel": 2, "name": "TB"}],
         r"lab.json: channel entry 2 \(channel 2\): channel 2 is already named 'TT'"),
        ([{"channel": 1, "name": "TT", "role": "tongue"}],
         r"lab.json: channel entry 1 \(channel 1\): unknown role 'tongue'"),
        ([{"channel": 0, "name": "TT"}], r"lab.json: channel entry 1: channel 0 is not"),
        ([{"channel": 1}], r"lab.json: channel entry 1 \(channel 1\): no name"),
    ],
)
def test_a_bad_layout_entry_is_one_line_naming_file_and_entry(tmp_path, entries, message):
    p = tmp_path / "lab.json"
    p.write_text(json.dumps({"name": "lab", "channels": entries}))
    with pytest.raises(FormatError, match=message) as e:
        SensorLayout.load(p)
    assert "\n" not in str(e.value)


def test_a_layout_beyond_the_file_names_the_channel(tmp_path):
    p = tmp_path / "lab.json"
    p.write_text(json.dumps({"channels": [{"channel": 17, "name": "TT"}]}))
    with pytest.raises(UsageError, match=r"^layout: .* has 17 channels, x.pos has 16 "
                                         r"\(channel 17, TT, is beyond them\)"):
        decide_layout(16, layout=p, source="x.pos")


def test_the_rule_without_a_layout():
    medina = SensorLayout.builtin("medina2022")
    assert decide_layout(medina.names) == medina
    own = decide_layout(["TT", "REF", "wand", "BPF", ""])
    assert own.names == ["TT", "REF", "wand", "BPF", "Ch5"]
    assert [c.role for c in own] == [ChannelRole.ARTICULATOR, ChannelRole.REFERENCE,
                                     ChannelRole.ARTICULATOR, ChannelRole.BITEPLATE,
                                     ChannelRole.ARTICULATOR]  # fmt: skip
    stated = decide_layout(["A", "B", "C"], roles=["reference", "articulator", ""])
    assert stated.references == [0]
    with pytest.raises(UsageError, match="roles: 2 roles for 3 channels"):
        decide_layout(["A", "B", "C"], roles=["reference", "articulator"])


def test_haskins_names_are_grouped_by_their_canonical_sensor():
    lay = decide_layout(["TR", "TB", "TT", "UL", "LL", "ML", "JAW", "JAWL", "REF"])
    assert [c.canonical for c in lay] == ["TD", "TB", "TT", "UL", "LL", "LCL", "LI", "LJ", "UI"]
    assert lay.references == [8]


def test_unplugged_channels_are_unused():
    pos = np.random.default_rng(0).normal(0, 20, (50, 5, 3)).astype(np.float32)
    rms = np.ones((50, 5), np.float32)
    pos[:, 1] = 0.0
    rms[:, 1] = 0.0  # unplugged, as Carstens' software writes it
    pos[:, 3] = np.nan
    rms[:, 3] = 0.0  # never tracked
    pos[:, 4] = 0.0  # zeros, but the device fitted something: not silent
    assert silent_channels(pos, rms) == [1, 3]
    lay = decide_layout(["TT", "Ch2", "UL", "Ch4", "LL"], positions=pos, rms=rms)
    assert lay.unused == [1, 3] and "no signal" in lay.channels[1].description


@given(st.integers(0, 199), st.integers(0, 2))
def test_one_sample_anywhere_makes_a_channel_used(frame, axis):
    pos = np.zeros((200, 2, 3), np.float32)
    rms = np.zeros((200, 2), np.float32)
    pos[frame, 1, axis] = 0.25
    assert silent_channels(pos, rms) == [0]


def test_a_channel_is_never_found_by_position():
    lay = SensorLayout("x", (Channel("UI", ChannelRole.REFERENCE), Channel("TT")))
    assert lay.find("LMA") is None
    with pytest.raises(UsageError, match="no channel 'LMA'"):
        lay.index("LMA")


def test_the_documented_lab_layout_reads_and_fits_a_16_channel_file(tmp_path):
    text = (DOCS / "formats.md").read_text("utf-8")
    block = re.search(r"```toml\n(# lab-layout.toml.*?)```", text, re.S)
    assert block, "docs/formats.md has the lab layout example"
    p = tmp_path / "lab-layout.toml"
    p.write_text(block.group(1))
    lay = decide_layout(16, layout=p)
    assert [lay.channels[i].canonical for i in lay.references] == ["RMA", "LMA", "NAS"]
    assert lay.references == [0, 1, 2]
    assert {lay.channels[i].canonical for i in range(3, 9)} >= {"TD", "TB", "TT", "UL", "LL", "LI"}
