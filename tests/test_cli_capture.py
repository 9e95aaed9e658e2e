"""``emacap capture`` and ``emacap devices`` through the real CLI entry point."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
from markers import needs_jack

from emacap.cli.devices import usb_devices
from emacap.cli.main import main
from emacap.formats.pos import read_pos
from emacap.formats.wav import read_wav
from emacap.simulators import EmaSimulator, FaultConfig, SimConfig
from emacap.simulators.servers import TcpServer
from emacap.simulators.usb_backend import SimUsbBackend


def test_capture_sim_writes_the_simulator_frames(tmp_path, capsys):
    out = tmp_path / "0001.pos"
    rc = main(["capture", "--device", "sim://?seed=4&realtime=0", "--frames", "300",
               "--out", str(out)])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "wrote" in stdout and "300 samples" in stdout and "stats     frames 300" in stdout
    pos = read_pos(out)
    assert (pos.n_samples, pos.n_channels, pos.rate_hz) == (300, 16, 250.0)
    assert pos.header.version == "V002" and set(pos.header.fields) == {
        "NumberOfChannels", "SamplingFrequencyHz"}  # as the AG501 writes it
    ref = EmaSimulator(SimConfig(seed=4)).next_frames(300)
    assert np.array_equal(np.asarray(pos.frames().to_pos_array()), ref.to_pos_array(),
                          equal_nan=True)


def test_capture_over_tcp_with_drops_fills_lost_frames_with_nan(tmp_path, capsys):
    out = tmp_path / "drops.pos"
    config = SimConfig(seed=6, keep_truth=False, faults=FaultConfig(disconnect_every_s=0.4))
    with TcpServer(EmaSimulator(config), port=0) as server:
        rc = main(["capture", "--device", server.url, "--seconds", "1.5", "--out", str(out),
                   "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    st = summary["stats"]
    assert st["reconnects"] >= 1 and st["frames_lost"] > 0
    # 1.5 s of device time; the block that crossed it was cut, so the device may have
    # delivered (and lost) a few frames more than the file holds
    assert summary["samples"] == 375
    assert 0 < summary["filled_nan"] <= st["frames_lost"]
    assert summary["samples"] <= st["frames"] + st["frames_lost"]
    data = np.asarray(read_pos(out).frames().to_pos_array())
    ref = EmaSimulator(config).next_frames(summary["first_seq"] + len(data)).to_pos_array()
    ref = ref[summary["first_seq"] :]
    hole = np.isnan(data[:, :, :6]).all(axis=(1, 2))  # GapFiller: NaN x..rms, extra 0
    assert hole.sum() == summary["filled_nan"]
    # Every sample is the device frame with that index, or a NaN stand-in for a lost one.
    assert np.array_equal(data[~hole], ref[~hole], equal_nan=True)


def test_capture_from_a_finite_replay_stops_at_its_end(tmp_path, capsys):
    first = tmp_path / "a.pos"
    assert main(["capture", "--device", "sim://?realtime=0", "--frames", "120",
                 "--out", str(first)]) == 0
    again = tmp_path / "b.pos"
    capsys.readouterr()
    assert main(["capture", "--device", f"replay://{first}?speed=max", "--frames", "1000",
                 "--out", str(again), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["samples"] == 120 and summary["source_ended"]
    assert again.read_bytes() == first.read_bytes()


def test_capture_unknown_scheme_is_one_line(tmp_path, capsys):
    rc = main(["capture", "--device", "foo://x", "--frames", "3", "--out",
               str(tmp_path / "x.pos")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "unknown device scheme 'foo'" in err and "tcp" in err and "Traceback" not in err


def test_capture_bad_frames_option_names_it(tmp_path, capsys):
    rc = main(["capture", "--device", "sim://", "--frames", "0", "--out", str(tmp_path / "x.pos")])
    assert rc == 2 and "--frames" in capsys.readouterr().err


def test_capture_audio_without_wav_is_a_usage_error(tmp_path, capsys):
    rc = main(["capture", "--device", "sim://", "--frames", "5", "--out", str(tmp_path / "x.pos"),
               "--audio", "0"])
    assert rc == 2 and "--audio: give --wav" in capsys.readouterr().err


def test_capture_unreachable_device_is_one_line(tmp_path, capsys):
    rc = main(["capture", "--device", "tcp://127.0.0.1:1?timeout=0.5", "--frames", "5",
               "--out", str(tmp_path / "x.pos")])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1 and "cannot connect" in err


def test_devices_lists_every_section_and_never_crashes(capsys):
    assert main(["devices", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert set(listing) == {"audio", "serial", "usb"}
    for section in listing.values():
        assert "error" in section or "devices" in section or "ports" in section
    assert main(["devices"]) == 0
    text = capsys.readouterr().out
    assert "audio devices" in text and "serial ports" in text and "USB devices" in text


def test_usb_listing_finds_the_simulated_device():
    listing = usb_devices(backend=SimUsbBackend(serial="AB12"))
    (dev,) = listing["devices"]
    assert dev["usb"] == "1209:0001" and dev["url"] == "usb://1209:0001?serial=AB12"
    assert dev["product"] == "emacap EMA1 simulator"
    assert usb_devices(backend=SimUsbBackend(vid=0x1234))["devices"] == []




@needs_jack
def test_capture_with_audio_through_jack(tmp_path, capsys):
    pos, wav = tmp_path / "0001.pos", tmp_path / "0001.wav"
    rc = main(["capture", "--device", "sim://?seed=1", "--seconds", "1", "--out", str(pos),
               "--wav", str(wav), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    samples, rate = read_wav(wav)
    assert rate == 48000 and samples.shape[1] == 2
    assert len(samples) == summary["wav"]["samples"]
    # One second of frames and of audio, give or take the start-up of each stream.
    assert abs(summary["samples"] / 250 - len(samples) / 48000) < 0.25


def test_capture_from_a_missing_lsl_stream_is_one_line(tmp_path):
    # A fresh process with no liblsl configuration: liblsl's INFO chatter stays off stderr.
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "LSLAPICFG"}
    env["HOME"] = str(tmp_path)
    out = subprocess.run([sys.executable, "-m", "emacap", "capture", "--device",
                          "lsl://emacap-no-such-stream?timeout=0.3", "--frames", "3",
                          "--out", str(tmp_path / "x.pos")],
                         capture_output=True, text=True, cwd=tmp_path, env=env, timeout=60)
    assert out.returncode == 1
    assert out.stderr.count("\n") == 1 and "no LSL stream with name=" in out.stderr


def test_capture_v003_names_the_sensors_and_the_device(tmp_path, capsys):
    out = tmp_path / "0001.pos"
    assert main(["capture", "--device", "sim://?seed=2&realtime=0", "--frames", "5",
                 "--out", str(out), "--pos-version", "V003"]) == 0
    fields = read_pos(out).header.fields
    names = SimConfig(seed=2).layout.names
    assert fields["ChannelNames"] == ",".join(names) and fields["Device"] == "emacap-sim SIM-0002"
    assert fields["Generator"].startswith("emacap ")


def test_devices_shows_the_usb_vid_pid_of_serial_ports(monkeypatch, capsys):
    # No USB-serial adapter exists here: pyserial's enumeration is the one thing faked.
    from serial.tools import list_ports, list_ports_common

    adapter = list_ports_common.ListPortInfo("/dev/ttyUSB0", skip_link_detection=True)
    adapter.vid, adapter.pid, adapter.serial_number = 0x0403, 0x6001, "FT1234"
    adapter.description = "FT232R USB UART"
    plain = list_ports_common.ListPortInfo("/dev/ttyS0", skip_link_detection=True)
    monkeypatch.setattr(list_ports, "comports", lambda: [plain, adapter])
    assert main(["devices", "--json"]) == 0
    ports = json.loads(capsys.readouterr().out)["serial"]["ports"]
    assert ports[1] == {"device": "/dev/ttyUSB0", "url": "serial:///dev/ttyUSB0",
                        "usb": "0403:6001", "serial_number": "FT1234",
                        "description": "FT232R USB UART"}
    assert ports[0]["usb"] is None
    assert main(["devices"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"serial:///dev/ttyUSB0 +0403:6001 +FT232R USB UART, serial FT1234\n", text)


def test_capture_that_loses_its_device_reports_what_it_got_then_fails(tmp_path, capsys):
    out = tmp_path / "lost.pos"
    config = SimConfig(seed=2, keep_truth=False, faults=FaultConfig(disconnect_every_s=0.3))
    with TcpServer(EmaSimulator(config), port=0) as server:
        rc = main(["capture", "--device", server.url + "?reconnect=0", "--seconds", "5",
                   "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert rc == 1 and captured.err.count("\n") == 1 and "connection lost" in captured.err
    summary = json.loads(captured.out)
    assert "connection lost" in summary["error"] and summary["samples"] > 0
    assert summary["stats"]["frames"] == summary["samples"]
    assert read_pos(out).n_samples == summary["samples"]  # what came before is on disk


@pytest.mark.parametrize("seconds", [0.4, 1.0, 4.0])
def test_capture_seconds_stores_seconds_times_rate_samples(tmp_path, capsys, seconds):
    # realtime=0 delivers as fast as it can: the length is counted on the device's clock.
    out = tmp_path / "t.pos"
    assert main(["capture", "--device", "sim://?seed=3&realtime=0", "--seconds", str(seconds),
                 "--out", str(out)]) == 0
    assert read_pos(out).n_samples == round(seconds * 250)


def test_capture_seconds_in_real_time_stores_exactly_seconds_times_rate(tmp_path, capsys):
    out = tmp_path / "t.pos"
    assert main(["capture", "--device", "sim://?seed=3", "--seconds", "0.5", "--out",
                 str(out)]) == 0
    assert read_pos(out).n_samples == 125  # not 126: the block that crossed the limit is cut


def test_capture_of_a_wave_tsv_replay_puts_a_nan_frame_at_the_lost_meas_id(tmp_path, capsys,
                                                                          data_dir):
    from emacap.formats.wave_tsv import read_wave_tsv

    tsv = data_dir / "ndi_wave" / "Example3.tsv"
    out = tmp_path / "wave.pos"
    assert main(["capture", "--device", f"replay://{tsv}?speed=max", "--frames", "100000",
                 "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    src = read_wave_tsv(tsv).frames
    first = int(src.seq[0])
    assert summary["first_seq"] == first
    data = np.asarray(read_pos(out).frames().to_pos_array())
    assert len(data) == src.seq[-1] - first + 1
    lost = 106 - first  # MeasId 105 -> 107
    assert np.isnan(data[lost, :, :6]).all()
    # every delivered frame sits at its own MeasId: none moved earlier
    np.testing.assert_array_equal(data[src.seq - first], src.to_pos_array())


def test_capture_refuses_to_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "0001.pos"
    args = ["capture", "--device", "sim://?realtime=0", "--frames", "5", "--out", str(out)]
    assert main(args) == 0
    before = out.read_bytes()
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err and "exists" in err and "--force" in err
    assert out.read_bytes() == before
    assert main([*args, "--force", "--pos-version", "V003"]) == 0
    assert out.read_bytes() != before


def test_capture_refuses_an_existing_wav_before_touching_anything(tmp_path, capsys):
    out, wav = tmp_path / "0001.pos", tmp_path / "0001.wav"
    wav.write_bytes(b"old audio")
    rc = main(["capture", "--device", "sim://?realtime=0", "--frames", "5", "--out", str(out),
               "--wav", str(wav)])
    err = capsys.readouterr().err
    assert rc == 2 and "--wav" in err and "exists" in err
    assert not out.exists() and wav.read_bytes() == b"old audio"


@pytest.mark.parametrize("layout", ["beside", "sibling"])
def test_an_old_wav_never_pairs_with_a_new_pos(tmp_path, capsys, layout):
    from emacap.formats.trial import find_wav

    if layout == "beside":
        out, old = tmp_path / "0001.pos", tmp_path / "0001.wav"
    else:  # the AG501 software's pos/ and wav/ folders
        (tmp_path / "pos").mkdir()
        (tmp_path / "wav").mkdir()
        out, old = tmp_path / "pos" / "0001.pos", tmp_path / "wav" / "0001.wav"
    old.write_bytes(b"audio of another take")
    args = ["capture", "--device", "sim://?realtime=0", "--frames", "5", "--out", str(out)]
    assert main(args) == 2  # no audio device, no --force: refused, nothing written
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(old) in err and "--force" in err
    assert not out.exists() and old.exists()
    assert main([*args, "--force"]) == 0  # --force: the stale .wav goes, the new .pos stands alone
    assert out.exists() and not old.exists() and find_wav(out) is None


def test_a_stale_wav_stays_when_the_device_cannot_be_opened(tmp_path, capsys):
    out, old = tmp_path / "0001.pos", tmp_path / "0001.wav"
    old.write_bytes(b"keep me")
    rc = main(["capture", "--device", "tcp://127.0.0.1:1?timeout=0.3", "--frames", "5",
               "--out", str(out), "--force"])
    assert rc == 1 and old.read_bytes() == b"keep me"


@pytest.mark.parametrize("name", ["c.mat", "c.POS.txt", "c", "c.wav"])
def test_capture_refuses_an_out_suffix_it_does_not_write(tmp_path, capsys, name):
    out = tmp_path / name
    rc = main(["capture", "--device", "sim://?realtime=0", "--frames", "5", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--out" in err and ".pos" in err
    assert not out.exists()


def test_capture_refuses_a_wav_suffix_it_does_not_write(tmp_path, capsys):
    rc = main(["capture", "--device", "sim://?realtime=0", "--frames", "5", "--out",
               str(tmp_path / "a.pos"), "--wav", str(tmp_path / "a.flac")])
    err = capsys.readouterr().err
    assert rc == 2 and "--wav" in err and ".wav" in err


def test_capture_from_a_wave_whose_frame_counter_is_always_zero_stops_at_n(tmp_path, capsys):
    # ematoblender's RTC3D server sends frame number 0 in every frame: seq comes from
    # arrival order, so --frames 90 stores exactly 90 samples and the .pos gets a sidecar
    from emacap.formats.sidecar import read_json
    from emacap.recording_info import RecordingInfo
    from emacap.simulators.rtc3d_server import Rtc3dFaults, Rtc3dServer

    out = tmp_path / "x.pos"
    faults = Rtc3dFaults(counter_zero=True)
    with Rtc3dServer.from_simulator(seed=5, rate_hz=100, faults=faults, speed=2) as srv:
        rc = main(["capture", "--device", f"ndiwave://127.0.0.1:{srv.port}", "--frames", "90",
                   "--out", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["samples"] == 90 and read_pos(out).n_samples == 90
    assert summary["stats"]["seq_source"] == "arrival" and summary["stats"]["counter_faults"] == 1
    sidecar = tmp_path / "x.capture.json"
    assert summary["provenance"] == str(sidecar)
    record = read_json(sidecar)
    info = RecordingInfo.from_dict(record["info"])
    steps = {s.name: s.params for s in info.provenance.steps}
    assert steps["capture"]["samples"] == 90
    assert steps["device_seq"]["seq_source"] == "arrival"
    assert "arrival order" in steps["device_seq"]["note"]
    assert record["stats"]["seq_source"] == "arrival"

    # a capture with an honest counter over it leaves no stale sidecar
    with Rtc3dServer.from_simulator(seed=5, rate_hz=100, speed=2) as srv:
        assert main(["capture", "--device", srv.url, "--frames", "30", "--out", str(out),
                     "--force"]) == 0
    assert "seq  " not in capsys.readouterr().out
    assert read_pos(out).n_samples == 30 and not sidecar.exists()


def test_capture_text_report_names_the_counter_fault(tmp_path, capsys):
    from emacap.simulators.rtc3d_server import Rtc3dFaults, Rtc3dServer

    out = tmp_path / "r.pos"
    faults = Rtc3dFaults(counter_restart_after=40)
    with Rtc3dServer.from_simulator(seed=5, rate_hz=100, faults=faults, speed=2) as srv:
        assert main(["capture", "--device", srv.url, "--frames", "90", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "counter_restarts 1" in text and "seq_source device" in text
    assert "frame counter went back" in text and "r.capture.json" in text
    assert read_pos(out).n_samples == 90
