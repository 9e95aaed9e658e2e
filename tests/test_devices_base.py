import numpy as np
import pytest

from emacap.devices import Device, open_device, parse_device_url
from emacap.devices.registry import backend_class
from emacap.errors import DeviceError, UsageError
from emacap.model import FrameBlock, FrameFlag


class ListDevice(Device):
    """A finite in-memory source: exercises the base class's accounting."""

    def __init__(self, blocks, **kw):
        super().__init__("list://", **kw)
        self._blocks = list(blocks)

    def _open(self):
        pass

    def _close(self):
        pass

    def _read_internal(self, timeout):
        if not self._blocks:
            self._end_of_stream()
            return None
        return self._blocks.pop(0)


def _block(seqs):
    fb = FrameBlock.from_pos_array(np.zeros((len(seqs), 2, 7), np.float32))
    fb.seq = np.asarray(seqs, np.int64)
    return fb


def test_gap_accounting_within_and_across_blocks():
    dev = ListDevice([_block([0, 1, 2]), _block([5, 6, 8]), _block([9])])
    with dev:
        blocks = list(dev)
    assert [len(b) for b in blocks] == [3, 3, 1]
    assert dev.stats.frames == 7 and dev.stats.gaps == 2 and dev.stats.frames_lost == 3
    assert blocks[1].flags[0] & FrameFlag.GAP_BEFORE and blocks[1].flags[2] & FrameFlag.GAP_BEFORE
    assert not blocks[1].flags[1] & FrameFlag.GAP_BEFORE
    assert (blocks[0].host_time_ns > 0).all()


def test_read_requires_open():
    with pytest.raises(DeviceError, match="not open"):
        ListDevice([]).read()


def test_url_parsing_and_unknown_schemes():
    u = parse_device_url("tcp://127.0.0.1:7501?reconnect=0&x=2.5")
    assert (u.scheme, u.host, u.port) == ("tcp", "127.0.0.1", 7501)
    assert u.option("x", kind=float) == 2.5 and u.option("reconnect", kind=bool) is False
    with pytest.raises(UsageError, match="option x"):
        u.option("x", kind=int)
    with pytest.raises(UsageError, match="no scheme"):
        open_device("/dev/ttyUSB0")
    with pytest.raises(UsageError, match="unknown device scheme 'foo'"):
        backend_class("foo")


def test_options_keyword_then_url_then_default():
    dev = ListDevice([])
    dev.url = "list://?rate=200&fast=yes"
    dev.options = {"rate": "250"}
    assert dev._option("rate", 1.0, float) == 250.0  # the keyword wins
    assert dev._option("fast", False, bool) is True  # from the URL
    assert dev._option("seed", 7, int) == 7  # the default
    dev.options = {"rate": "fast"}
    with pytest.raises(UsageError, match="option rate='fast'"):
        dev._option("rate", 1.0, float)


def test_entry_point_plugins_add_backends(tmp_path, monkeypatch):
    # A real (if tiny) installed distribution: dist-info with an entry point, on sys.path.
    (tmp_path / "emacap_plugin_demo.py").write_text(
        "import numpy as np\n"
        "from emacap.devices import Device\n"
        "from emacap.model import FrameBlock\n"
        "class DemoDevice(Device):\n"
        "    def _open(self):\n"
        "        self._info.n_channels, self._info.rate_hz = 1, 100.0\n"
        "    def _close(self):\n"
        "        pass\n"
        "    def _read_internal(self, timeout):\n"
        "        return FrameBlock.from_pos_array(np.zeros((2, 1, 7), np.float32))\n"
    )
    info = tmp_path / "emacap_plugin_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: emacap-plugin-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[emacap.devices]\ndemo = emacap_plugin_demo:DemoDevice\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with open_device("demo://anything") as dev:
        assert type(dev).__name__ == "DemoDevice" and len(dev.read(0.1)) == 2
    with pytest.raises(UsageError, match=r"known: .*demo"):
        backend_class("nope")
