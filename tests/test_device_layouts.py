"""A device's layout comes from the one rule (emacap.sensors.decide_layout): record,
capture and the live monitor agree on references and unused channels, and a lab's
``--layout`` names a device's channels by number (the real-labs issue)."""

from __future__ import annotations

import json

import numpy as np

from emacap.acquisition.monitor import QaMonitor
from emacap.cli.main import main
from emacap.devices.base import DeviceInfo
from emacap.formats import read_recording
from emacap.model import FrameBlock
from emacap.sensors import ChannelRole, SensorLayout

LAB = """\
name = "lab"
[[channels]]
channel = 1
name = "RM"
role = "reference"
[[channels]]
channel = 2
name = "LM"
role = "reference"
[[channels]]
channel = 3
name = "NOSE"
role = "reference"
[[channels]]
channel = 4
name = "TT"
"""


def test_a_device_that_names_its_sensors_gets_their_roles():
    medina = SensorLayout.builtin("medina2022")
    info = DeviceInfo(n_channels=16, sensor_names=medina.names)
    assert info.layout() == medina
    own = DeviceInfo(n_channels=4, sensor_names=["TT", "REF", "LM", "RM"]).layout()
    assert own.references == [1, 2, 3]
    stated = DeviceInfo(n_channels=3, sensor_names=["A", "B", "C"],
                        sensor_roles=["reference", "reference", "articulator"]).layout()  # fmt: skip
    assert stated.references == [0, 1]
    generic = DeviceInfo(n_channels=5).layout()
    assert generic.names == ["Ch1", "Ch2", "Ch3", "Ch4", "Ch5"]


def test_record_from_tcp_saves_the_references_and_unused_channels(tmp_path):
    from emacap.simulators import EmaSimulator
    from emacap.simulators.config import SimConfig
    from emacap.simulators.servers import TcpServer

    prompts = tmp_path / "p.txt"
    prompts.write_text("hello\n")
    d = tmp_path / "session"
    with TcpServer(EmaSimulator(SimConfig(seed=2, keep_truth=False)), port=0) as server:
        rc = main(["record", "--device", server.url, "--protocol", str(prompts),
                   "--subject", "S01", "--out", str(d), "--auto", "--auto-seconds", "0.5"])  # fmt: skip
    assert rc == 0
    layout = SensorLayout.from_dict(json.loads((d / "session.json").read_text())["layout"])
    roles = {c.name: c.role for c in layout}
    assert [n for n, r in roles.items() if r is ChannelRole.REFERENCE] == ["UI", "LMA", "RMA"]
    assert all(roles[f"Ch{c}"] is ChannelRole.UNUSED for c in (14, 15, 16))


def test_capture_writes_the_labs_layout_by_channel_number(tmp_path, capsys):
    lab = tmp_path / "lab.toml"
    lab.write_text(LAB)
    out = tmp_path / "x.pos"
    rc = main(["capture", "--device", "sim://?seed=3&realtime=0", "--frames", "50", "--out",
               str(out), "--pos-version", "V003", "--layout", str(lab)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    rec = read_recording(out)
    assert rec.layout.names[:4] == ["RM", "LM", "NOSE", "TT"] and rec.layout.references == [0, 1, 2]
    assert rec.layout.names[4] == "Ch5"  # not in the lab's file
    bad = tmp_path / "bad.toml"
    bad.write_text(LAB + '[[channels]]\nchannel = 4\nname = "TB"\n')
    rc = main(["capture", "--device", "sim://?seed=3&realtime=0", "--frames", "5", "--out",
               str(tmp_path / "y.pos"), "--layout", str(bad)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc != 0 and err.count("\n") == 1
    assert "bad.toml: channel entry 5 (channel 4): channel 4 is already named 'TT'" in err


def test_the_live_monitor_raises_no_alarm_for_an_unplugged_channel():
    layout = SensorLayout.generic(3)
    mon = QaMonitor(layout, 250.0, sync_channel=None)
    n = 500
    pos = np.ones((n, 3, 3), np.float32)
    rms = np.ones((n, 3), np.float32)
    pos[:, 1] = 0.0
    rms[:, 1] = 0.0  # unplugged: zeros, rms 0
    pos[100:, 2] = np.nan  # a sensor lost after 0.4 s
    seq = np.arange(n)
    block = FrameBlock(seq, seq * 4_000_000, seq * 4_000_000, pos, np.zeros((n, 3, 2)), rms,
                       np.zeros(n, np.uint16))  # fmt: skip
    mon.on_frames(block)
    snap = mon.snapshot()
    assert [s.name for s in snap.sensors] == ["Ch1", "Ch3"]
    lost = {w.channel for w in mon.warnings() if w.kind.value == "sensor_lost" and not w.cleared}
    assert lost == {2}
