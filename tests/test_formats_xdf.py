"""XDF through pyxdf: the real example files read as their README says, a MoCap
stream from the test writer (tests/xdf_writer.py) as a recording, and the round
trip emacap's LSL outlet → an inlet writing XDF → ``emacap convert``."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from xdf_writer import (
    BOUNDARY,
    CLOCK_OFFSET,
    FILE_HEADER,
    SAMPLES,
    STREAM_FOOTER,
    STREAM_HEADER,
    XdfWriter,
    chunks,
)

from emacap.cli.main import main
from emacap.errors import FormatError
from emacap.formats import detect_format, read_recording
from emacap.formats.xdf import read_xdf, read_xdf_streams
from emacap.model import POS_FIELDS, ChannelRole

XDF = Path(__file__).parent / "data" / "xdf"
REAL = ("minimal.xdf", "clock_resets.xdf", "empty_streams.xdf")
_TYPES = {"x": "PositionX", "y": "PositionY", "z": "PositionZ", "phi": "OrientationH",
          "theta": "OrientationP", "rms": "RMS", "extra": "Extra"}  # fmt: skip


def _by_name(path: Path, **kw: bool) -> dict[str, object]:
    return {s.name: s for s in read_xdf_streams(path, **kw)}


# --- the real files, as tests/data/xdf/README.md says -----------------------------------


def test_minimal_reads_as_its_readme_says() -> None:
    raw = _by_name(XDF / "minimal.xdf", synchronize_clocks=False, dejitter_timestamps=False)
    eeg, txt = raw["SendDataC"], raw["SendDataString"]
    assert (eeg.stream_id, eeg.type, eeg.channel_count, eeg.channel_format, eeg.nominal_srate) == (
        0, "EEG", 3, "int16", 10.0)
    np.testing.assert_allclose(eeg.time_stamps, np.arange(51, 60) / 10)
    expected = [[192, 255, 238]] + [[10 + k, 20 + k, 30 + k] for k in (2, 3, 4, 5, 2, 3, 4, 5)]
    np.testing.assert_array_equal(eeg.time_series, expected)
    assert eeg.time_series.dtype == np.int16
    np.testing.assert_allclose(eeg.clock_times, [6.1, 7.1])
    np.testing.assert_allclose(eeg.clock_values, [-0.1, -0.1])
    assert eeg.footer["first_timestamp"] == "5.1" and eeg.footer["last_timestamp"] == "5.9"
    assert eeg.footer["sample_count"] == "9" and eeg.footer["writer"] == "LabRecorder xdfwriter"
    assert (txt.stream_id, txt.type, txt.channel_format) == (0x02C0FFEE, "StringMarker", "string")
    assert txt.stream_id == 46202862 and len(txt.clock_times) == 0
    values = [row[0] for row in txt.time_series]
    assert values[0].startswith("<?xml") and "<writer>LabRecorder xdfwriter</writer>" in values[0]
    assert values[1:] == ["Hello", "World", "from", "LSL"] * 2
    np.testing.assert_allclose(txt.time_stamps, np.arange(51, 60) / 10)
    # synchronized: the one clock segment's -0.1 s applies to the stamps before it too;
    # the string stream, with no offsets, is unchanged
    synced = _by_name(XDF / "minimal.xdf")
    np.testing.assert_allclose(synced["SendDataC"].time_stamps, np.arange(51, 60) / 10 - 0.1)
    np.testing.assert_allclose(synced["SendDataString"].time_stamps, np.arange(51, 60) / 10)


def test_clock_resets_reads_as_its_readme_says() -> None:
    # the README's tables are the stamps dejittered, before clock sync; its footers the
    # stamps as recorded
    raw = _by_name(XDF / "clock_resets.xdf", synchronize_clocks=False)
    recorded = _by_name(XDF / "clock_resets.xdf", synchronize_clocks=False,
                        dejitter_timestamps=False)["BioSemi"]  # fmt: skip
    assert recorded.footer["first_timestamp"] == "653150.379117"
    assert recorded.footer["last_timestamp"] == "261.9267033"
    np.testing.assert_allclose(recorded.time_stamps[[0, -1]], [653150.379117, 261.9267033])
    mk, eeg = raw["MyMarkerStream"], raw["BioSemi"]
    assert (mk.stream_id, mk.type, mk.channel_count, mk.channel_format, mk.n_samples) == (
        1, "Markers", 1, "string", 175)
    words = [r[0] for r in mk.time_series]
    assert words[:5] == ["XXX", "Test", "Blah", "Test", "Test-1-2-3"]
    assert words[-5:] == ["Test-1-2-3", "Testtest", "Test", "Test-1-2-3", "XXX"]
    np.testing.assert_allclose(mk.time_stamps[[0, 1, -1]], [653153.212188, 653156.001700, 259.653828],
                               atol=1e-6)  # fmt: skip
    assert (eeg.stream_id, eeg.type, eeg.channel_count, eeg.channel_format, eeg.n_samples,
            eeg.nominal_srate) == (2, "EEG", 8, "float32", 27815, 100.0)  # fmt: skip
    np.testing.assert_allclose(eeg.time_series[0], [0.142, 0.463, 0.354, 0.220, 0.761, 0.323,
                                                    0.312, 0.861], atol=5e-4)  # fmt: skip
    np.testing.assert_allclose(eeg.time_series[-1], [0.873, 0.064, 0.684, 0.153, 0.306, 0.123,
                                                     0.711, 0.892], atol=5e-4)  # fmt: skip
    np.testing.assert_allclose(eeg.time_stamps[[0, -1]], [653150.314061, 262.018644], atol=1e-6)
    for s, last_t, last_v in ((mk, 264.643002, 1121.166), (eeg, 264.638576, 1121.166)):
        np.testing.assert_allclose(s.clock_times[[0, -1]], [s.clock_times[0], last_t], atol=1e-6)
        np.testing.assert_allclose(s.clock_values[[0, -1]], [-652340.284, last_v], atol=1e-3)
    # synchronized with the reset handled: one increasing time line on the recorder's clock
    synced = _by_name(XDF / "clock_resets.xdf")
    for name in ("MyMarkerStream", "BioSemi"):
        assert np.all(np.diff(synced[name].time_stamps) > 0), name
    np.testing.assert_allclose(synced["BioSemi"].time_stamps[0], 653150.314061 - 652340.284,
                               atol=0.02)  # fmt: skip


def test_empty_streams_reads_as_its_readme_says() -> None:
    raw = _by_name(XDF / "empty_streams.xdf", synchronize_clocks=False, dejitter_timestamps=False)
    assert sorted(s.stream_id for s in raw.values()) == [1, 2, 3, 4]
    ctrl = raw["ctrl"]
    assert (ctrl.type, ctrl.channel_format, ctrl.nominal_srate) == ("control", "string", 0.0)
    assert ctrl.time_series == [['{"state": 2}']] and ctrl.desc["manufacturer"] == ["pylsltools"]
    np.testing.assert_allclose(ctrl.time_stamps, [91725.014004], atol=1e-6)
    for name in ("Empty marker stream: test stream 0 counter",
                 "Empty data stream: test stream 0 counter"):  # fmt: skip
        assert raw[name].n_samples == 0 and raw[name].footer["sample_count"] == "0"
    assert raw["Empty data stream: test stream 0 counter"].channels == [
        {"label": "ch:00", "type": "misc"}]
    data = raw["Data stream: test stream 0 counter"]
    assert (data.channel_format, data.nominal_srate, data.channels) == (
        "int32", 1.0, [{"label": "ch:00", "type": "misc"}])
    np.testing.assert_array_equal(data.time_series[:, 0], np.arange(10))
    np.testing.assert_allclose(data.time_stamps, 91725.213948 + np.arange(10), atol=1e-6)
    for s in raw.values():
        assert len(s.clock_values) == 7 and np.all(np.abs(s.clock_values) < 1e-4)


@pytest.mark.parametrize("name", REAL)
def test_a_file_without_mocap_names_its_streams(name: str, capsys: pytest.CaptureFixture[str],
                                                tmp_path: Path) -> None:  # fmt: skip
    assert detect_format(XDF / name) == "xdf"
    streams = read_xdf_streams(XDF / name)
    with pytest.raises(FormatError, match="no MoCap stream") as e:
        read_recording(XDF / name)
    for s in streams:
        assert repr(s.name) in str(e.value)
    code = main(["convert", str(XDF / name), str(tmp_path / "out.pos")])
    err = capsys.readouterr().err
    assert code != 0 and len(err.strip().splitlines()) == 1
    assert "no MoCap stream" in err and all(s.name in err for s in streams)
    assert not (tmp_path / "out.pos").exists()


# --- the test writer ---------------------------------------------------------------------


def _grammar(path: Path) -> list[str]:
    """The file's chunk structure as LabRecorder makes it: one file header first, every
    stream's header before its samples and offsets, footers last, boundaries between."""
    seen: set[int] = set()
    footers: set[int] = set()
    order: list[str] = []
    for i, (tag, sid, _) in enumerate(chunks(path)):
        assert (tag == FILE_HEADER) == (i == 0)
        if tag == FILE_HEADER:
            pass
        elif tag == STREAM_HEADER:
            seen.add(sid)  # type: ignore[arg-type]
        elif tag in (SAMPLES, CLOCK_OFFSET):
            assert sid in seen and sid not in footers
        elif tag == STREAM_FOOTER:
            footers.add(sid)  # type: ignore[arg-type]
        else:
            assert tag == BOUNDARY
        if not order or order[-1] != str(tag):
            order.append(str(tag))
    assert footers == seen
    return order


def test_the_writer_has_the_real_files_chunk_structure(tmp_path: Path) -> None:
    for name in REAL:
        _grammar(XDF / name)
    path = tmp_path / "w.xdf"
    with XdfWriter(path) as w:
        w.add_stream(0, "SendDataC", "EEG", 3, 10, "int16")
        w.add_stream(7, "SendDataString", "StringMarker", 1, 10, "string")
        w.boundary()
        rows = np.array([[192, 255, 238], [12, 22, 32], [13, 23, 33]], np.int16)
        w.samples(0, rows, [5.1, 5.2, None])  # a stamp left out: the reader deduces 5.3
        w.samples(7, [["Hello"], ["Wörld"]], [5.1, 5.2])
        w.boundary()
        w.clock_offset(0, 6.1, -0.1)
        w.clock_offset(0, 7.1, -0.1)
    assert _grammar(path)[0] == str(FILE_HEADER)
    # the same structure as minimal.xdf's: header, stream headers, boundary, samples,
    # boundary, offsets, footers
    assert _grammar(path) == _grammar(XDF / "minimal.xdf")
    raw = _by_name(path, synchronize_clocks=False, dejitter_timestamps=False)
    np.testing.assert_array_equal(raw["SendDataC"].time_series, rows)
    np.testing.assert_allclose(raw["SendDataC"].time_stamps, [5.1, 5.2, 5.3])
    assert [r[0] for r in raw["SendDataString"].time_series] == ["Hello", "Wörld"]
    np.testing.assert_allclose(raw["SendDataC"].clock_values, [-0.1, -0.1])
    assert raw["SendDataC"].footer["sample_count"] == "3"


def _mocap_desc(markers: list[str], fields: tuple[str, ...], unit: str) -> dict[str, object]:
    return {"channels": {"channel": [
        {"label": f"{m}_{f}", "marker": m, "type": _TYPES[f],
         "unit": unit if f in "xyz" else "degrees"} for m in markers for f in fields]}}  # fmt: skip


def test_any_mocap_stream_in_meters_with_a_lost_sample_and_a_clock_offset(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """Not emacap's stream: 3 markers with only positions, in meters, 100 Hz, the
    source clock 2.5 s behind the recorder's, sample 7 never recorded."""
    rng = np.random.default_rng(1)
    n, rate, offset = 40, 100.0, 2.5
    xyz = rng.uniform(-0.05, 0.05, (n, 9))
    src_t = 10.0 + np.arange(n) / rate
    keep = np.arange(n) != 7
    path = tmp_path / "m.xdf"
    with XdfWriter(path) as w:
        w.add_stream(3, "Optotrak", "MoCap", 9, rate, "double64",
                     _mocap_desc(["TT", "UI", "UL"], ("x", "y", "z"), "meters"))  # fmt: skip
        w.add_stream(4, "Mic", "Audio", 1, 8000, "float32")
        w.add_stream(5, "BioSemi", "EEG", 2, 100, "float32")  # not loaded, but named
        w.samples(5, np.zeros((3, 2)), [10.0, 10.01, 10.02])
        audio = np.arange(8000, dtype=np.float32)[:, None] / 8000
        w.samples(4, audio, list(9.9 + np.arange(8000) / 8000))  # 0.1 s before the EMA
        for a in range(0, n, 10):
            sl = slice(a, a + 10)
            w.samples(3, xyz[sl][keep[sl]], list(src_t[sl][keep[sl]]))
        for t in (9.0, 14.0):
            w.clock_offset(3, t, offset)
            w.clock_offset(4, t, offset)
    rec = read_recording(path)
    assert list(rec.layout.names) == ["TT", "UI", "UL"] and rec.rate_hz == rate
    assert rec.layout.channels[1].role is ChannelRole.REFERENCE  # UI: upper incisors
    np.testing.assert_array_equal(rec.frames.seq, np.arange(n))
    pos = rec.frames.positions
    got = np.delete(pos, 7, axis=0).reshape(n - 1, 9)
    np.testing.assert_allclose(got, xyz[keep] * 1000, rtol=1e-6)  # mm, float32
    assert np.isnan(pos[7]).all() and np.isnan(rec.frames.angles).all()
    # stamps on the recorder's clock: the source's plus the offset
    np.testing.assert_allclose(rec.frames.device_time_ns[keep] / 1e9, src_t[keep] + offset, atol=1e-6)
    # the audio starts at the first EMA sample: 0.1 s (800 samples) cut
    assert rec.audio_rate_hz == 8000 and rec.audio is not None
    np.testing.assert_array_equal(rec.audio[:5, 0], audio[800:805, 0])
    assert rec.info.provenance.sources == (str(path),)
    assert rec.metadata["xdf_streams"][2] == "'BioSemi' (EEG, 2 ch float32 at 100 Hz)"
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "format    xdf" in out and "3 at 100 Hz, layout xdf:Optotrak" in out


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n_sensors=st.integers(1, 4), rate=st.sampled_from([100.0, 200.0, 250.0]),
       n=st.integers(3, 120), seed=st.integers(0, 2**16), offset=st.floats(-1000, 1000),
       lead=st.integers(-50, 50), data=st.data())  # fmt: skip
def test_mocap_values_seq_and_audio_start_for_any_stream(
        tmp_path: Path, n_sensors: int, rate: float, n: int, seed: int, offset: float,
        lead: int, data: st.DataObject) -> None:  # fmt: skip
    """emacap's channel layout, jittered stamps (under a fifth of a period), lost samples
    inside the recording, a clock offset, int16 audio starting `lead` samples early."""
    rng = np.random.default_rng(seed)
    sensors = [f"S{i}" for i in range(n_sensors)]
    values = rng.uniform(-200, 200, (n, n_sensors * 7)).astype(np.float32)
    lost = data.draw(st.sets(st.integers(1, n - 2), max_size=n // 3))
    keep = np.array([i not in lost for i in range(n)])
    src_t = 50.0 + np.arange(n) / rate + rng.uniform(-0.2, 0.2, n) / rate
    arate = 1000.0
    pcm = rng.integers(-32768, 32767, (int(n / rate * arate) + 100, 1)).astype(np.int16)
    path = tmp_path / "h.xdf"
    with XdfWriter(path) as w:
        w.add_stream(1, "ema", "MoCap", n_sensors * 7, rate, "float32",
                     _mocap_desc(sensors, POS_FIELDS, "millimeters"))  # fmt: skip
        w.add_stream(2, "mic", "Audio", 1, arate, "int16")
        w.samples(1, values[keep], list(src_t[keep]))
        w.samples(2, pcm, list(50.0 - lead / arate + np.arange(len(pcm)) / arate))
        for t in (40.0, 60.0):
            w.clock_offset(1, t, offset)
            w.clock_offset(2, t, offset)
    rec = read_xdf(path)
    assert list(rec.layout.names) == sensors and len(rec.frames) == n
    np.testing.assert_array_equal(rec.frames.seq, np.arange(n))
    flat = rec.frames.to_pos_array().reshape(n, -1)
    np.testing.assert_array_equal(flat[keep], values[keep])
    assert np.isnan(rec.frames.positions[~keep]).all()
    assert rec.audio is not None and rec.audio_rate_hz == arate
    # the EMA's first instant is its grid's origin, the median fit over the jittered stamps
    jitter = float(np.median(src_t[keep] - 50.0 - np.flatnonzero(keep) / rate))
    cut = lead + int(round(jitter * arate))
    got = rec.audio[max(0, -cut):, 0]
    np.testing.assert_array_equal(got[:50], pcm[max(0, cut):max(0, cut) + 50, 0] / 32768.0)
    assert not rec.audio[:max(0, -cut)].any()


def test_a_mocap_stream_without_positions_or_with_an_unknown_unit(tmp_path: Path) -> None:
    for fields, unit, why in ((("phi", "theta"), "mm", "no channel of type PositionX"),
                              (("x", "y", "z"), "furlongs", "unknown position unit")):  # fmt: skip
        path = tmp_path / f"{unit}.xdf"
        with XdfWriter(path) as w:
            w.add_stream(1, "m", "MoCap", len(fields), 100, "float32",
                         _mocap_desc(["TT"], fields, unit))  # fmt: skip
            w.samples(1, np.zeros((2, len(fields))), [1.0, 1.01])
        with pytest.raises(FormatError, match=why):
            read_xdf(path)


# --- the round trip: emacap's LSL outlet → a recorder writing XDF → emacap convert -------


def test_lsl_outlet_to_xdf_to_pos(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pylsl = pytest.importorskip("pylsl")
    from emacap.acquisition.lsl_outlet import AudioOutlet, EmaOutlet
    from emacap.formats.pos import read_pos
    from emacap.formats.wav import read_wav
    from emacap.model import AudioBlock, FrameBlock
    from emacap.protocols.lsl import CONVENTION

    name = f"emacap-xdf-{uuid.uuid4().hex[:8]}"
    sensors = ["TT", "TB", "UI", "ML", "MR"]
    n, rate, arate = 500, 250.0, 8000.0
    rng = np.random.default_rng(7)
    data = rng.uniform(-80, 80, (n, len(sensors), 7)).astype(np.float32)
    audio = np.zeros((int(n / rate * arate), 2), np.float32)
    audio[:, 0] = rng.uniform(-0.5, 0.5, len(audio))
    lead = 400  # audio samples recorded before the first EMA frame (50 ms)
    click = 300  # frame whose instant the sync channel marks
    audio[lead + int(click / rate * arate), 1] = 1.0
    aud = AudioOutlet(name + "-audio", ["speech", "sync"], arate, sync_channel=1)
    with EmaOutlet(name, sensors, rate) as ema:
        inlets = []
        for stream in (name, name + "-audio"):
            found = pylsl.resolve_byprop("name", stream, 1, 10)
            assert found, f"{stream} not resolved"
            inlets.append(pylsl.StreamInlet(found[0], max_buflen=60))
        for inlet in inlets:
            inlet.open_stream(timeout=10)
        ema.wait_for_consumers(5)
        t0 = pylsl.local_clock()
        stamps = t0 + np.arange(n) / rate
        ema.push(FrameBlock.from_pos_array(data), stamps)
        aud.push(AudioBlock(0, audio, arate), t0 + (len(audio) - 1 - lead) / arate)
        got: list[tuple[list[np.ndarray], list[np.ndarray]]] = [([], []), ([], [])]
        want = (n, len(audio))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and any(
                sum(len(c) for c in got[i][0]) < want[i] for i in range(2)):
            for i, inlet in enumerate(inlets):
                chunk, ts = inlet.pull_chunk(timeout=0.2, max_samples=100000)
                if ts:
                    got[i][0].append(np.asarray(chunk, np.float32))
                    got[i][1].append(np.asarray(ts))
        offsets = [(pylsl.local_clock(), inlet.time_correction(timeout=5)) for inlet in inlets]
        infos = [inlet.info(timeout=5) for inlet in inlets]
        aud.close()
    path = tmp_path / "session.xdf"
    with XdfWriter(path) as w:  # as LabRecorder: headers with the full desc, data, offsets
        for sid, info in enumerate(infos, start=1):
            w.add_stream(sid, info.name(), info.type(), info.channel_count(),
                         info.nominal_srate(), "float32", _desc_of(info.as_xml()))  # fmt: skip
        for sid, (vals, ts) in enumerate(got, start=1):
            for v, t in zip(vals, ts, strict=True):
                w.samples(sid, v, list(t))
            w.clock_offset(sid, *offsets[sid - 1])
            w.clock_offset(sid, offsets[sid - 1][0] + 5, offsets[sid - 1][1])
    out = tmp_path / "out.pos"
    assert main(["convert", str(path), str(out)]) == 0, capsys.readouterr().err
    capsys.readouterr()
    pos = read_pos(out)
    rec = pos.to_recording()
    assert list(rec.layout.names) == sensors and pos.rate_hz == rate
    np.testing.assert_array_equal(pos.frames().to_pos_array(), data)  # bit-exact
    np.testing.assert_array_equal(rec.frames.seq, np.arange(n))
    wav, wav_rate = read_wav(out.with_suffix(".wav"))
    assert wav_rate == arate and wav.shape[1] == 2
    # timing: the audio before the first frame is cut, the sync click is where frame
    # `click` is
    assert len(wav) == len(audio) - lead
    assert abs(int(np.argmax(wav[:, 1])) - click / rate * arate) <= 1
    np.testing.assert_allclose(wav[:, 0], audio[lead:, 0], atol=1 / 32767)
    back = read_xdf(path)
    assert back.info.sync_channel == 1 and back.metadata["xdf_stream"] == name
    assert CONVENTION == "EMA-LSL-2"


def _desc_of(xml_text: str) -> dict[str, object]:
    """A stream's ``desc`` from its info XML, as the writer's nested dicts."""
    import xml.etree.ElementTree as ET

    def conv(e: ET.Element) -> object:
        kids = list(e)
        if not kids:
            return e.text or ""
        d: dict[str, object] = {}
        for k in kids:
            v = conv(k)
            if k.tag in d:
                prev = d[k.tag]
                d[k.tag] = [*prev, v] if isinstance(prev, list) else [prev, v]
            else:
                d[k.tag] = v
        return d

    desc = ET.fromstring(xml_text).find("desc")
    out = conv(desc) if desc is not None else {}
    return out if isinstance(out, dict) else {}
