"""The LSL outlet tap, read by a real pylsl inlet in another process (as
LabRecorder would), and by emacap's own lsl:// inlet."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
import uuid
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from emacap.devices import open_device
from emacap.model import AudioBlock, FrameBlock
from emacap.protocols.lsl import CONVENTION, STREAM_TYPE
from emacap.simulators import SimConfig, simulate_trial

pylsl = pytest.importorskip("pylsl")

N_FRAMES, N_AUDIO = 250, 48000  # 1 s of each

# The other process: resolve both streams by name, say so, pull until it has
# everything, and write what it got (values exactly, as .npy) and the info XML.
INLET = textwrap.dedent("""
    import json, sys
    import numpy as np
    import pylsl
    name, n_frames, n_audio, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    inlets = []
    for stream in (name, name + "-audio"):
        found = pylsl.resolve_byprop("name", stream, 1, 20)
        assert found, stream
        inlet = pylsl.StreamInlet(found[0], max_buflen=60)
        inlet.open_stream(20)
        inlets.append(inlet)
    print("ready", flush=True)
    got = []
    for inlet, want in zip(inlets, (n_frames, n_audio)):
        rows, stamps = [], []
        while len(stamps) < want:
            chunk, ts = inlet.pull_chunk(timeout=20.0, max_samples=want - len(stamps))
            assert ts, "no samples"
            rows += chunk
            stamps += ts
        got.append((np.asarray(rows, np.float32), np.asarray(stamps)))
    np.save(out + "-ema.npy", got[0][0]); np.save(out + "-ema-t.npy", got[0][1])
    np.save(out + "-audio.npy", got[1][0]); np.save(out + "-audio-t.npy", got[1][1])
    infos = [inlet.info(10) for inlet in inlets]
    json.dump({"xml": [i.as_xml() for i in infos], "type": [i.type() for i in infos],
               "rate": [i.nominal_srate() for i in infos]}, open(out + ".json", "w"))
""")


def _name() -> str:
    return f"emacap-tap-{uuid.uuid4().hex[:8]}"


def _with_reception(frames: FrameBlock, t0_ns: int, rng: np.random.Generator) -> FrameBlock:
    """Host times as a device link gives them: blocks arrive 1..15 ms after their last frame."""
    fb = frames.copy()
    for i in range(0, len(fb), 5):
        fb.host_time_ns[i:i + 5] = (t0_ns + int(fb.device_time_ns[min(i + 4, len(fb) - 1)])
                                    + int(rng.integers(1_000_000, 15_000_000)))
    return fb


def test_another_process_resolves_both_streams_with_mocap_metadata_and_gets_every_value(tmp_path):
    from emacap.acquisition.lsl_outlet import LslOutletTap

    rec, _ = simulate_trial(SimConfig(seed=2), N_FRAMES / 250)
    name = _name()
    tap = LslOutletTap(name, rec.layout, rec.rate_hz, audio_channels=2, max_blocks=10_000)
    out = str(tmp_path / "got")
    child = subprocess.Popen([sys.executable, "-c", INLET, name, str(N_FRAMES), str(N_AUDIO), out],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ))  # conftest's LSLAPICFG: streams stay here
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready", \
            child.stderr.read() if child.stderr else ""
        assert tap.ema.wait_for_consumers(20)
        t0 = time.monotonic_ns()
        frames = _with_reception(rec.frames, t0, np.random.default_rng(0))
        for i in range(0, N_FRAMES, 5):
            assert tap.put_frames(frames[i:i + 5])
        for a in range(0, N_AUDIO, 960):
            assert tap.put_audio(AudioBlock(a, rec.audio[a:a + 960], 48000.0,
                                            host_time_ns=t0 + (a + 960) * 20833 + 2_000_000))
        _, err = child.communicate(timeout=60)
        assert child.returncode == 0, err
    finally:
        child.kill()
        tap.close()
    assert tap.errors == 0 and not tap.dropped.any
    ema, ema_t = np.load(out + "-ema.npy"), np.load(out + "-ema-t.npy")
    np.testing.assert_array_equal(ema, rec.frames.to_pos_array().reshape(N_FRAMES, -1))
    np.testing.assert_array_equal(np.load(out + "-audio.npy"), rec.audio[:N_AUDIO])
    # the reception jitter (1..15 ms) is gone: stamps on the frame grid, as lsl:// needs
    np.testing.assert_array_equal(np.round((ema_t - ema_t[0]) * 250), np.arange(N_FRAMES))
    assert np.abs(np.diff(ema_t) - 0.004).max() < 1e-5  # at most 200 ppm of slew
    # ... and they are the sampling instants, within the first block's latency
    shift = pylsl.local_clock() - time.monotonic()
    sampled = (t0 + rec.frames.device_time_ns) * 1e-9 + shift
    assert 0.0005 < (ema_t - sampled).min() and (ema_t - sampled).max() < 0.016
    audio_t = np.load(out + "-audio-t.npy")
    assert abs((audio_t[-1] - audio_t[0]) - (N_AUDIO - 1) / 48000) < 0.002
    meta = json.load(open(out + ".json"))
    assert meta["type"] == [STREAM_TYPE, "Audio"] and meta["rate"] == [250.0, 48000.0]
    ema_xml, audio_xml = (ET.fromstring(x) for x in meta["xml"])
    chans = ema_xml.findall("desc/channels/channel")
    assert len(chans) == 7 * rec.layout.n_channels
    first = [{k: c.findtext(k) for k in ("label", "marker", "type", "unit")} for c in chans[:7]]
    s = rec.layout.names[0]
    assert first == [
        {"label": f"{s}_x", "marker": s, "type": "PositionX", "unit": "millimeters"},
        {"label": f"{s}_y", "marker": s, "type": "PositionY", "unit": "millimeters"},
        {"label": f"{s}_z", "marker": s, "type": "PositionZ", "unit": "millimeters"},
        {"label": f"{s}_phi", "marker": s, "type": "OrientationH", "unit": "degrees"},
        {"label": f"{s}_theta", "marker": s, "type": "OrientationP", "unit": "degrees"},
        {"label": f"{s}_rms", "marker": s, "type": "RMS", "unit": ""},
        {"label": f"{s}_extra", "marker": s, "type": "Extra", "unit": ""},
    ]
    assert [c.findtext("marker") for c in chans[::7]] == rec.layout.names
    assert ema_xml.findtext("desc/emacap/convention") == CONVENTION
    assert [(c.findtext("label"), c.findtext("type"), c.findtext("unit"))
            for c in audio_xml.findall("desc/channels/channel")] == [
        ("speech", "Audio", "normalized"), ("sync", "Sync", "normalized")]


def test_emacaps_lsl_inlet_reads_the_tap_back_with_its_seq_and_names():
    from emacap.acquisition.lsl_outlet import LslOutletTap

    rec, _ = simulate_trial(SimConfig(seed=3, audio_speech=False), 0.4)
    name = _name()
    tap = LslOutletTap(name, rec.layout, rec.rate_hz)
    try:
        with open_device(f"lsl://{name}", timeout=10) as dev:
            assert dev.info.sensor_names == rec.layout.names and dev.info.protocol == CONVENTION
            frames = _with_reception(rec.frames, time.monotonic_ns(), np.random.default_rng(1))
            for i in range(0, len(frames), 5):
                tap.put_frames(frames[i:i + 5])
            blocks: list[FrameBlock] = []
            while sum(len(b) for b in blocks) < len(rec.frames):
                b = dev.read(timeout=10)
                assert b is not None
                blocks.append(b)
    finally:
        tap.close()
    got = FrameBlock.concat(blocks)
    np.testing.assert_array_equal(got.to_pos_array(), rec.frames.to_pos_array())
    np.testing.assert_array_equal(got.seq, np.arange(len(rec.frames)))
    assert dev.stats.gaps == 0


def test_a_block_the_stream_cannot_hold_is_a_tap_error_not_a_pipeline_one():
    from emacap.acquisition.lsl_outlet import LslOutletTap

    rec, _ = simulate_trial(SimConfig(seed=3, audio_speech=False), 0.1)
    tap = LslOutletTap(_name(), rec.layout, rec.rate_hz)
    assert tap.put_frames(rec.frames.select_channels([0, 1]))
    assert tap.put_frames(rec.frames)
    tap.close()
    assert tap.errors == 1 and "2 channels" in str(tap.last_error)
    assert tap.ema.frames_pushed == len(rec.frames)
