"""lsl://: a real pylsl outlet and inlet in process, resolved on this machine only."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest

from emacap.devices import open_device
from emacap.errors import DeviceError, DeviceTimeoutError, UsageError
from emacap.model import FrameBlock, FrameFlag
from emacap.protocols.lsl import CONVENTION, channel_labels, sensor_names_from_xml

pylsl = pytest.importorskip("pylsl")


def _name() -> str:
    return f"emacap-test-{uuid.uuid4().hex[:8]}"


class Ramp:
    """x = frame index, y = channel; every value distinct and exactly representable."""

    def __init__(self, n_channels: int) -> None:
        self.i = 0
        self.ch = n_channels

    def __call__(self, n: int) -> FrameBlock:
        d = np.zeros((n, self.ch, 7), np.float32)
        idx = np.arange(self.i, self.i + n)
        d[:] = idx[:, None, None] * 100 + np.arange(self.ch)[None, :, None] * 10 + np.arange(7)
        self.i += n
        return FrameBlock.from_pos_array(d, first_seq=int(idx[0]) if n else 0)


def _read_until(dev, n: int) -> FrameBlock:
    blocks: list[FrameBlock] = []
    while sum(len(b) for b in blocks) < n:
        b = dev.read(timeout=3.0)
        assert b is not None, "no samples from the outlet"
        blocks.append(b)
    return FrameBlock.concat(blocks)


def test_simulated_outlet_to_inlet_with_upstream_loss():
    from emacap.acquisition.lsl_outlet import EmaOutlet
    from emacap.simulators.lsl_outlet import OutletPublisher

    name = _name()
    names = ["TT", "TB", "UL"]
    with EmaOutlet(name, names, 250) as outlet:
        with open_device(f"lsl://{name}", timeout=5) as dev:
            assert dev.info.sensor_names == names and dev.info.n_channels == 3
            assert dev.info.rate_hz == 250 and dev.info.protocol == CONVENTION
            pub = OutletPublisher(outlet, Ramp(3), n_frames=100, block_frames=5,
                                  drop=[40, 41, 42]).start()
            pub.join(10)
            fb = _read_until(dev, 97)
            stats = dev.stats
    sent = FrameBlock.concat(pub.sent)
    np.testing.assert_array_equal(fb.to_pos_array(), sent.to_pos_array())
    expected_seq = np.array([i for i in range(100) if i not in (40, 41, 42)])
    np.testing.assert_array_equal(fb.seq, expected_seq)  # from timestamps × nominal rate
    assert stats.gaps == 1 and stats.frames_lost == 3
    assert fb.flags[40] & FrameFlag.GAP_BEFORE
    np.testing.assert_allclose(np.diff(fb.device_time_ns[:40]), 4_000_000, atol=2)  # 250 Hz
    # host time is the outlet's stamp on this host's monotonic clock: a constant offset
    assert np.ptp(fb.host_time_ns - fb.device_time_ns) < 1_000_000


def test_any_float32_outlet_is_accepted():
    name = _name()
    info = pylsl.StreamInfo(name, "Mocap", 14, 100, pylsl.cf_float32, name)
    outlet = pylsl.StreamOutlet(info)
    with open_device(f"lsl://{name}") as dev:
        assert dev.info.sensor_names == ["Ch1", "Ch2"] and dev.info.rate_hz == 100
        x = np.arange(3 * 14, dtype=np.float32).reshape(3, 14)
        t = pylsl.local_clock()
        outlet.push_chunk(x, [t - 0.02, t - 0.01, t])
        fb = _read_until(dev, 3)
    np.testing.assert_array_equal(fb.to_pos_array().reshape(3, 14), x)
    np.testing.assert_array_equal(fb.seq, [0, 1, 2])
    del outlet


def test_resolve_by_type_and_refuse_non_ema_streams():
    name = _name()
    odd = pylsl.StreamOutlet(pylsl.StreamInfo(name, "EEG", 5, 100, pylsl.cf_float32, name))
    with pytest.raises(DeviceError, match="5 channels"):
        open_device(f"lsl://{name}")
    with pytest.raises(DeviceTimeoutError, match="no LSL stream"):
        open_device(f"lsl://{_name()}?timeout=0.3")
    with pytest.raises(UsageError, match="no stream"):
        open_device("lsl://")
    with pytest.raises(UsageError, match="timeout"):
        open_device("lsl://x?timeout=0")
    del odd


def test_sensor_names_from_labels_or_defaults():
    labels = "".join(f"<channel><label>{lab}</label></channel>" for lab in channel_labels(["A", "B"]))
    xml = f"<info><desc><channels>{labels}</channels></desc></info>"
    assert sensor_names_from_xml(xml, 2) == ["A", "B"]
    assert sensor_names_from_xml("<info/>", 2) == ["Ch1", "Ch2"]
    assert sensor_names_from_xml("not xml", 1) == ["Ch1"]
    assert channel_labels(["TT"]) == ["TT_x", "TT_y", "TT_z", "TT_phi", "TT_theta", "TT_rms",
                                      "TT_extra"]


def test_inlet_recovers_when_the_outlet_comes_back_and_counts_the_gap():
    # liblsl re-resolves a lost stream by source_id; the samples missed meanwhile
    # show as a seq gap, because seq comes from the sampling instants.
    from emacap.acquisition.lsl_outlet import EmaOutlet

    name, source = _name(), _name()
    ramp, rate = Ramp(2), 100.0

    def push(outlet, t0, n):
        block = ramp(n)
        outlet.push(block, t0 + block.seq / rate)  # sampling instants at the nominal rate

    outlet = EmaOutlet(name, ["A", "B"], rate, source_id=source)
    with open_device(f"lsl://{name}", timeout=5) as dev:
        t0 = outlet.clock()
        push(outlet, t0, 30)
        first = _read_until(dev, 30)
        outlet.close()
        del outlet  # the stream goes away: the inlet's connection breaks
        ramp.i += 20  # frames the device made while its outlet was gone
        again = EmaOutlet(name, ["A", "B"], rate, source_id=source)
        blocks = []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # until liblsl has reconnected (1-5 s here)
            push(again, t0, 1)
            b = dev.read(timeout=0.01)
            if b is not None:
                blocks.append(b)
                if sum(len(b) for b in blocks) >= 5:
                    break
        assert blocks, "the inlet did not recover"
        later = FrameBlock.concat(blocks)
        stats = dev.stats
    assert list(first.seq) == list(range(30))
    np.testing.assert_array_equal(later.positions[:, 0, 0], later.seq * 100)  # x = 100 × index
    assert stats.gaps == 1 and stats.frames_lost == later.seq[0] - 30 >= 20
    assert later.flags[0] & FrameFlag.GAP_BEFORE
