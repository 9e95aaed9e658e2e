"""Carstens cs5recorder: the codec on scripted bytes, the device against the simulated
recorder over loopback TCP, and the command line on it."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emacap.devices import open_device
from emacap.devices.cs5 import Sequencer, decide_reading
from emacap.errors import (
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    FormatError,
    UsageError,
)
from emacap.model import FrameBlock, FrameFlag
from emacap.protocols.cs5 import (
    DATA_DTYPE,
    DATA_SIZE,
    Cs5Parser,
    DataStruct,
    Reply,
    block_to_structs,
    channel_bits,
    decode_structs,
    encode_reply,
    plausible,
    rate_from_reply,
    read_replies,
    recorder_state,
    structs_to_block,
)
from emacap.simulators import EmaSimulator, SimConfig
from emacap.simulators.cs5_server import Cs5Faults, Cs5Server, rest_pose_head


def _struct(cnt: int, sweep: int = 0, x: float = 1.0) -> bytes:
    recs = np.zeros(1, DATA_DTYPE)
    recs["cnt"], recs["sweep"] = cnt, sweep
    recs["pos"][0, :, 0] = x
    recs["pos_ok"] = 0xFFFF
    return recs.tobytes()


# --- the codec ---------------------------------------------------------------------------
def test_struct_layout_is_3120_bytes_little_endian():
    assert DATA_SIZE == 3120 == 8 + 2 * 864 + 4 + 12 + 24 + 2 * 672
    raw = _struct(0x01020304, 7)
    assert raw[:8] == b"\x04\x03\x02\x01\x07\x00\x00\x00"
    offsets = {name: DATA_DTYPE.fields[name][1] for name in DATA_DTYPE.names}
    assert offsets == {"cnt": 0, "sweep": 4, "data_s": 8, "data_c": 872, "tax_dist": 1736,
                       "amp_ok": 1740, "pos_ok": 1744, "sens_is_ref": 1748, "reserved": 1752,
                       "pos": 1776, "head": 2448}  # as docs/protocol.md's table


def test_a_scripted_session_parses_into_replies_and_structs():
    welcome = b"200-Welcome to cs5recorder\r\n200 ready\r\ncs5recorder 2.1\r\n.\r\n"
    prepared = b"200 OK\nrsPrepared\nSamplingFrequencyHz=500\n.\n"  # bare \n line ends too
    stream = welcome + prepared + _struct(5) + b"500 no data\r\n" + _struct(6) + b"200 Bye\r\n"
    items = read_replies(stream, ["sprepare", "data", "data", "data", "exit"])
    w, p, s1, err, s2, bye = items
    assert (w.code, w.text, w.lines, w.payload) == (
        200, "ready", ["200-Welcome to cs5recorder", "200 ready"], "cs5recorder 2.1")
    assert p.payload == "rsPrepared\nSamplingFrequencyHz=500" and recorder_state(p) == "rsPrepared"
    assert rate_from_reply(p) == 500 and rate_from_reply(w) is None
    assert isinstance(s1, DataStruct) and s1.offset == len(welcome + prepared)
    assert decode_structs(s1.data)["cnt"][0] == 5 and decode_structs(s2.data)["cnt"][0] == 6
    assert (err.code, err.payload, err.ok) == (500, None, False)  # no payload: a struct follows
    assert (bye.code, bye.payload) == (200, None)  # no payload: nothing follows


def test_the_status_is_the_final_lines_code_not_a_prefix():
    (r,) = read_replies(b"200-Welcome to cs5recorder\r\n500 recorder busy\r\n")
    assert (r.code, r.ok, r.status_line) == (500, False, "500 recorder busy")
    (r,) = read_replies(b"250\r\n")  # a bare code is a final line
    assert (r.code, r.text) == (250, "")
    with pytest.raises(FormatError, match="skipped") as e:
        read_replies(b"2000 not a status line\r\n")
    assert e.value.offset == 0


def test_payload_rules():
    p = Cs5Parser()
    assert p.feed(b"200 Welcome\r\n") == [] and p.pending is not None  # rule 5: wait
    assert p.finish().payload is None and p.pending is None
    p.sent("sstart")
    # nothing else due: a first line that looks like a status line is payload
    (r,) = p.feed(b"200 OK\r\n250 Hz\r\n.\r\n")
    assert r.payload == "250 Hz" and rate_from_reply(r) == 250
    p.sent("sstop")
    p.sent("exit")  # sent before the answer to sstop came: its status line ends sstop's reply
    (r,) = p.feed(b"200 stopped\r\n200 Bye\r\n")
    assert r.text == "stopped" and r.payload is None and p.pending.text == "Bye"
    p.sent("data")  # rule 1: a struct due ends the pending reply at once
    bye, s = p.feed(_struct(1))
    assert bye.payload is None and isinstance(s, DataStruct) and p.due == ()
    p.sent("data")
    assert p.feed(b"500 busy\r\n") == [] and p.due == ()  # the text answered the data
    (r,) = p.feed(b"\x00" * 4)  # rule 4: binary follows; with nothing due, it is skipped
    assert r.code == 500 and r.offset == 13 + 19 + 22 + DATA_SIZE
    # skipped one by one, each time 4 bytes are there to show that no status line begins
    assert p.bytes_skipped == 1 and p.buffered == 3 and p.first_skipped == r.offset + 10


def test_a_cut_struct_is_an_error_naming_its_offset():
    with pytest.raises(FormatError, match="cut short") as e:
        decode_structs(_struct(1) + _struct(2)[:100], "x.bin", offset=40)
    assert e.value.offset == 40 + DATA_SIZE and e.value.path == "x.bin"
    with pytest.raises(FormatError, match="left over") as e:
        read_replies(b"200 hi\r\n" + _struct(3)[:10], ["data"])
    assert e.value.offset == 8


@pytest.mark.parametrize("shift", [1, 2, 3, 4, 8, 12, 52, 100, 1001, 1744, 2000])
def test_plausibility_catches_a_shifted_struct(shift):
    rng = np.random.default_rng(shift)
    fb = FrameBlock.from_pos_array(rng.uniform(-80, 80, (2, 16, 7)).astype(np.float32))
    recs = block_to_structs(fb, np.array([9, 10]), 1, references=[10, 11, 12])
    recs["data_s"] = rng.uniform(0.001, 2.0, recs["data_s"].shape)  # amplitudes, V
    recs["data_c"] = rng.uniform(-2.0, 2.0, recs["data_c"].shape)
    good = recs.tobytes()
    assert plausible(decode_structs(good)).all()
    assert not plausible(decode_structs(good[shift:shift + DATA_SIZE])).any()


def test_masks_roles_and_nan_positions():
    fb = FrameBlock.from_pos_array(np.arange(2 * 3 * 7, dtype=np.float32).reshape(2, 3, 7))
    fb.positions[1, 2] = np.nan
    recs = block_to_structs(fb, np.array([4, 5]), 2, references=[0, 2])
    assert list(recs["pos_ok"]) == [0b111, 0b011] and list(recs["sens_is_ref"]) == [0b101] * 2
    assert channel_bits(recs["sens_is_ref"][0], 3).tolist() == [True, False, True]
    back = structs_to_block(recs, recs["cnt"], 3, 250.0)
    assert np.array_equal(back.to_pos_array(), fb.to_pos_array(), equal_nan=True)
    assert back.device_time_ns.tolist() == [16_000_000, 20_000_000]


_LINE = st.text("abcdefghijklmnopqrstuvwxyz0123456789 =.:-", min_size=1, max_size=30).filter(
    lambda s: s != "." and not (s[:3].isdigit() and s[3:4] in (" ", "-", "")))
_REPLY = st.tuples(st.integers(100, 599), _LINE, st.lists(_LINE, max_size=3),
                   st.none() | st.lists(_LINE, max_size=4))


@settings(max_examples=80, deadline=None)
@given(_REPLY, st.lists(st.one_of(_REPLY, st.integers(0, 2**24 - 1)), max_size=12),
       st.integers(1, 4000), st.integers(0, 2**32 - 1))
def test_any_chunking_gives_the_same_replies(welcome, exchanges, chunk, seed):
    """A session fed in pieces of any size, the commands sent as a client sends them:
    every reply (lines, payload) and struct comes out as it went in."""
    rng = np.random.default_rng(seed)
    exchanges = [welcome, *exchanges]
    parser = Cs5Parser()
    got: list = []
    want: list = []
    for i, ex in enumerate(exchanges):
        if i:
            parser.sent("data" if isinstance(ex, int) else "sstart")
        if isinstance(ex, int):
            wire = _struct(ex, x=float(rng.normal()))
            want.append(("struct", wire))
        else:
            code, text, more, payload = ex
            wire = encode_reply(code, text, None if payload is None else "\n".join(payload),
                                [(code, m) for m in more])
            want.append((code, text, len(more) + 1, None if payload is None else payload))
        for k in range(0, len(wire), chunk):
            got += parser.feed(wire[k:k + chunk])
    last = parser.finish()
    got += [last] if last is not None else []
    seen = [("struct", g.data) if isinstance(g, DataStruct) else
            (g.code, g.text, len(g.lines), None if g.payload is None else
             (g.payload.split("\n") if g.payload else [])) for g in got]
    assert seen == want and parser.bytes_skipped == 0 and parser.buffered == 0


def test_sequencer_counter_and_constant_readings():
    seq = Sequencer("counter", 250.0)
    got = [seq.next(_struct(c, s), 0) for c, s in [(7, 0), (7, 0), (8, 0), (11, 0), (2, 1)]]
    assert got == [(7, 0), None, (8, 0), (11, 0), (12, int(FrameFlag.CLOCK_JUMP))]
    assert seq.repeats == 1
    seq = Sequencer("counter", 250.0)  # a u32 counter wraps
    assert [seq.next(_struct(c), 0)[0] for c in (2**32 - 2, 2**32 - 1, 1)] == [
        2**32 - 2, 2**32 - 1, 2**32 + 1]
    const = Sequencer("constant", 250.0)
    got = [const.next(_struct(16, x=x), t) for x, t in [(1, 0), (1, 1), (2, 4_000_000)]]
    assert got == [(0, 0), None, (1, 0)]
    const.resumed()  # after a reconnect 40 ms later: seq moves on by the host time
    assert const.next(_struct(16, x=3), 44_000_000) == (11, 0)
    assert decide_reading([_struct(16, x=1), _struct(16, x=2)]) == "constant"
    assert decide_reading([_struct(1), _struct(2)]) == decide_reading([_struct(1)]) == "counter"


# --- the device against the simulated recorder ---------------------------------------------
def _sim(seed: int = 3) -> EmaSimulator:
    return EmaSimulator(SimConfig(seed=seed))


def _read(dev, n: int) -> FrameBlock:
    blocks: list[FrameBlock] = []
    while sum(len(b) for b in blocks) < n:
        b = dev.read(timeout=3.0)
        assert b is not None, "the recorder stopped answering"
        blocks.append(b)
    return FrameBlock.concat(blocks)


def _assert_frames_equal(fb: FrameBlock, truth: FrameBlock) -> None:
    assert np.array_equal(fb.seq, truth.seq)
    assert np.array_equal(fb.positions, truth.positions, equal_nan=True)  # float32 exact
    assert np.array_equal(fb.angles, truth.angles, equal_nan=True)
    assert np.array_equal(fb.rms, truth.rms, equal_nan=True)


def test_device_gets_the_simulators_frames_exactly_once():
    truth = _sim().next_frames(120)
    with Cs5Server.from_simulator(_sim(), realtime=False, repeat=3) as srv:
        with open_device(srv.url + "?poll=0") as dev:
            info = dev.info
            assert (info.model, info.n_channels, info.rate_hz, info.frame) == (
                "Carstens AG501 (cs5recorder)", 16, 250.0, "device")
            assert info.sensor_names == [f"Ch{i + 1}" for i in range(16)]
            refs = _sim().layout.references
            assert [i for i, r in enumerate(info.sensor_roles) if r == "reference"] == refs
            assert dev.cnt_reading == "counter" and dev.recorder_state == "rsPrepared"
            fb = _read(dev, 120)[:120]
            assert dev.repeats >= 2 * 119 and dev.stats.gaps == 0
            assert (fb.host_time_ns > 0).all() and (fb.extra == truth.extra).all()
    _assert_frames_equal(fb, truth)
    assert srv.commands[:3] == ["sprepare", "sprepare", "data"]  # rsPreparing, then rsPrepared
    assert srv.commands[-1] == "exit"


def test_frame_head_takes_the_recorders_head_copy():
    sim = _sim()
    head = rest_pose_head(sim.rest_rotation, sim.rest_translation)
    truth = _sim().next_frames(40)
    with Cs5Server.from_simulator(sim, realtime=False) as srv:
        with open_device(srv.url, frame="head", poll=0) as dev:
            assert dev.info.frame == "head"
            fb = _read(dev, 40)[:40]
    want = head(truth)
    assert np.array_equal(fb.positions, want[:, :, :3], equal_nan=True)
    assert np.array_equal(fb.angles, truth.angles, equal_nan=True)
    tracked = truth.valid()
    assert np.abs(fb.positions[tracked] - truth.positions[tracked]).max() > 10  # another frame


def test_skipped_samples_are_gaps_and_fewer_channels_are_kept():
    truth = _sim().next_frames(60)
    faults = Cs5Faults(skip_every=7)
    with Cs5Server.from_simulator(_sim(), realtime=False, faults=faults) as srv:
        with open_device(srv.url + "?poll=0&channels=4") as dev:
            assert dev.info.n_channels == 4
            fb = _read(dev, 40)
            stats = dev.stats
    keep = np.isin(truth.seq, fb.seq)
    _assert_frames_equal(fb[: keep.sum()], truth[keep].select_channels(range(4))[: len(fb)])
    assert stats.gaps == len(fb.gaps()) >= 4 and stats.frames_lost == stats.gaps
    assert all(fb.flags[i] & FrameFlag.GAP_BEFORE for i in fb.gaps())


@pytest.mark.parametrize("forced", ["", "&cnt=constant"])
def test_a_constant_cnt_is_read_by_content(forced):
    truth = _sim().next_frames(50)
    faults = Cs5Faults(constant_cnt=24)
    with Cs5Server.from_simulator(_sim(), realtime=False, repeat=2, faults=faults) as srv:
        with open_device(srv.url + "?poll=0" + forced) as dev:
            assert dev.cnt_reading == "constant"
            fb = _read(dev, 50)[:50]
            assert dev.repeats >= 49
    assert np.array_equal(fb.seq, np.arange(50))  # arrival order of new samples
    assert np.array_equal(fb.positions, truth.positions, equal_nan=True)


def test_text_answers_and_short_structs_are_counted_never_shifting_the_stream():
    truth = _sim().next_frames(60)
    faults = Cs5Faults(text_every=5, short_every=7, short_by=100)
    with Cs5Server.from_simulator(_sim(), realtime=False, repeat=2, faults=faults) as srv:
        with open_device(srv.url + "?poll=0&quiet=0.05") as dev:
            fb = _read(dev, 60)[:60]
            stats = dev.stats
    _assert_frames_equal(fb, truth)
    # the last answer may have been on its way when the device closed
    texts, shorts = srv.texts_sent, srv.shorts_sent
    assert texts >= 5 and shorts >= 5 and stats.gaps == 0
    assert texts - 1 <= stats.messages <= texts
    assert texts + shorts - 1 <= stats.bad_headers <= texts + shorts
    assert stats.bytes_skipped in ((shorts - 1) * (DATA_SIZE - 100), shorts * (DATA_SIZE - 100))


def test_a_welcome_that_says_200_but_is_500_is_refused():
    with Cs5Server.from_simulator(_sim(), faults=Cs5Faults(false_ok=True)) as srv:
        with pytest.raises(DeviceError, match="status 500 in '200-Welcome"):
            open_device(srv.url)


def test_a_stall_reconnects_without_losing_frames():
    truth = _sim().next_frames(60)
    with Cs5Server.from_simulator(_sim(), realtime=False, faults=Cs5Faults(stall_after=20)) as srv:
        with open_device(srv.url + "?poll=0&stall_timeout=0.3") as dev:
            fb = _read(dev, 60)[:60]
            assert dev.stats.reconnects == 1 and srv.connections == 2
    _assert_frames_equal(fb, truth)


def test_a_stall_without_reconnect_times_out():
    with Cs5Server.from_simulator(_sim(), realtime=False, faults=Cs5Faults(stall_after=10)) as srv:
        with open_device(srv.url + "?poll=0&stall_timeout=0.3&reconnect=0") as dev:
            with pytest.raises(DeviceTimeoutError, match="no answer to 'data' within 0.3 s"):
                for _ in range(100):
                    dev.read(timeout=2.0)
            assert dev.stats.frames == 10  # every frame before the stall was delivered
            with pytest.raises(DeviceTimeoutError):
                dev.read(timeout=0.1)


def test_a_disconnect_reconnects_and_the_running_counter_shows_the_gap():
    faults = Cs5Faults(disconnect_after=40, outage_s=0.1)
    with Cs5Server.from_simulator(_sim(), faults=faults, speed=2) as srv:
        with open_device(srv.url) as dev:
            blocks = []
            while dev.stats.reconnects < 2:
                b = dev.read(timeout=3.0)
                assert b is not None, "no frames after a reconnect"
                blocks.append(b)
            blocks.append(_read(dev, 5))
            st_ = dev.stats
    fb = FrameBlock.concat(blocks)
    assert srv.connections >= 3 and st_.gaps >= 2
    assert st_.frames + st_.frames_lost == fb.seq[-1] - fb.seq[0] + 1 and st_.frames == len(fb)
    assert np.array_equal(np.flatnonzero(fb.flags & FrameFlag.GAP_BEFORE), fb.gaps())


def test_a_disconnect_without_reconnect_is_reported_after_the_frames():
    faults = Cs5Faults(disconnect_after=12)
    with Cs5Server.from_simulator(_sim(), realtime=False, faults=faults) as srv:
        with open_device(srv.url + "?poll=0&reconnect=0") as dev:
            # a close with the next 'data' unread may come as a reset
            with pytest.raises(DeviceDisconnectedError, match="closed the connection|reset"):
                for _ in range(100):
                    dev.read(timeout=2.0)
            assert dev.stats.frames == 12


@pytest.mark.parametrize("announce,url_rate,want", [(True, "", 200.0), (False, "", 250.0),
                                                    (True, "&rate=100", 100.0)])
def test_the_rate_a_reply_names_else_250_else_the_option(announce, url_rate, want):
    sim = EmaSimulator(SimConfig(seed=1, rate_hz=200))
    with Cs5Server.from_simulator(sim, realtime=False, announce_rate=announce) as srv:
        with open_device(srv.url + "?poll=0" + url_rate) as dev:
            assert dev.info.rate_hz == want
            fb = _read(dev, 3)
    assert fb.device_time_ns[0] == round(fb.seq[0] * 1e9 / want)


def test_bad_options():
    with pytest.raises(UsageError, match="no host"):
        open_device("cs5://")
    for bad, what in [("channels=25", "channels"), ("frame=occlusal", "frame"),
                      ("cnt=maybe", "cnt"), ("rate=-1", "rate")]:
        with pytest.raises(UsageError, match=what):
            open_device(f"cs5://127.0.0.1?{bad}")
    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]
    with pytest.raises(DeviceError, match="cannot connect"):
        open_device(f"cs5://127.0.0.1:{port}?timeout=0.5")


def _scripted(script: list[tuple[str | None, bytes]]):
    """A recorder that plays ``script``: (command expected, bytes answered); None = on connect."""
    listener = socket.create_server(("127.0.0.1", 0))
    heard: list[str] = []
    done = threading.Event()

    def serve() -> None:
        conn, _ = listener.accept()
        buf = b""
        with conn:
            for expect, answer in script:
                while expect is not None and b"\n" not in buf:
                    data = conn.recv(4096)
                    if not data:
                        return
                    buf += data
                if expect is not None:
                    line, buf = buf.split(b"\n", 1)
                    heard.append(line.decode())
                conn.sendall(answer)
            done.wait(10)

    threading.Thread(target=serve, daemon=True).start()
    return listener, heard, done


def test_an_implausible_struct_resynchronises_by_polling_afresh():
    good = [_struct(c) for c in range(1, 6)]
    bad = bytearray(_struct(3))
    bad[1740:1744] = b"\xff\xff\xff\xff"  # ampOK with bits above channel 24
    script = [(None, encode_reply(200, "Welcome")), ("sprepare", encode_reply(200, "OK", "rsPrepared")),
              ("data", good[0]), ("data", good[1]), ("data", bytes(bad)),
              ("data", good[2]), ("data", good[3]), ("data", good[4])]
    listener, heard, done = _scripted(script)
    try:
        port = listener.getsockname()[1]
        with open_device(f"cs5://127.0.0.1:{port}?poll=0&cnt=counter&quiet=0.05") as dev:
            fb = _read(dev, 5)
            assert dev.stats.bad_headers == 1 and dev.stats.bytes_skipped == 0
        assert fb.seq.tolist() == [1, 2, 3, 4, 5] and heard[:2] == ["sprepare", "data"]
        assert fb.positions[:, 0, 0].tolist() == [1.0] * 5
    finally:
        done.set()
        listener.close()


# --- the command line ------------------------------------------------------------------
def test_simulate_serve_makes_a_cs5_server():
    from emacap.simulators.servers import make_server

    srv = make_server("cs5://127.0.0.1:0?text_every=3&constant_cnt=7", _sim())
    try:
        assert isinstance(srv, Cs5Server) and srv.faults.text_every == 3
        assert srv.faults.constant_cnt == 7 and srv.references == _sim().layout.references
    finally:
        srv.stop()
    with pytest.raises(UsageError, match="unknown option 'bogus'"):
        make_server("cs5://127.0.0.1:0?bogus=1", _sim())


def test_capture_from_cs5_writes_the_simulators_frames(tmp_path, capsys):
    from emacap.cli.main import main
    from emacap.formats.pos import read_pos

    out = tmp_path / "0001.pos"
    with Cs5Server.from_simulator(_sim(4), realtime=False) as srv:
        rc = main(["capture", "--device", srv.url + "?poll=0", "--frames", "200",
                   "--out", str(out)])
    assert rc == 0 and "200 samples" in capsys.readouterr().out
    pos = read_pos(out)
    assert (pos.n_samples, pos.n_channels, pos.rate_hz) == (200, 16, 250.0)
    ref = _sim(4).next_frames(200).to_pos_array()
    assert np.array_equal(np.asarray(pos.frames().to_pos_array()), ref, equal_nan=True)


def test_record_auto_from_cs5(tmp_path, capsys):
    import json

    from emacap.cli.main import main

    prompts = tmp_path / "p.txt"
    prompts.write_text("hello\n")
    d = tmp_path / "session"
    with Cs5Server.from_simulator(_sim(5)) as srv:
        rc = main(["record", "--device", srv.url, "--protocol", str(prompts), "--subject", "S1",
                   "--out", str(d), "--auto", "--auto-seconds", "0.5"])
    assert rc == 0, capsys.readouterr().err
    (t,) = json.loads((d / "session.json").read_text())["trials"]
    assert t["status"] == "ok" and t["counts"]["frames"] > 0.5 * 250 * 0.5


def test_reply_dataclass_ok():
    assert Reply(226, "done").ok and not Reply(404, "x").ok
