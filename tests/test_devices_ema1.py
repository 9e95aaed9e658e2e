"""The EMA1 codec: round trips, resync after corruption, bounded buffers, seq unwrapping."""

import dataclasses
import struct
import tracemalloc
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emacap.errors import UsageError
from emacap.model import FrameBlock, FrameFlag
from emacap.protocols.ema1 import (
    FRAME_MAGIC,
    MAX_MESSAGE,
    CommandReader,
    Ema1Decoder,
    encode_command,
    encode_frames,
    encode_message,
    frame_size,
)


def make_block(n, ch=16, first_seq=0, seed=0):
    rng = np.random.default_rng(seed)
    data = rng.normal(0, 30, size=(n, ch, 7)).astype(np.float32)
    data[rng.random((n, ch)) < 0.05, 0:3] = np.nan  # untracked sensors
    fb = FrameBlock.from_pos_array(data, rate_hz=250.0, first_seq=first_seq)
    fb.flags = np.where(np.arange(n) % 250 == 0, FrameFlag.SYNC, 0).astype(np.uint16)
    return fb


def same_frames(a: FrameBlock, b: FrameBlock) -> bool:
    return (
        np.array_equal(a.seq, b.seq)
        and np.array_equal(a.device_time_ns, b.device_time_ns)
        and np.array_equal(a.flags, b.flags)
        and np.array_equal(a.to_pos_array(), b.to_pos_array(), equal_nan=True)
    )


def decode_all(chunks, decoder=None):
    dec = decoder or Ema1Decoder()
    frames, messages = [], []
    for c in chunks:
        got = dec.feed(c)
        frames += got.frames
        messages += got.messages
    return dec, (FrameBlock.concat(frames) if frames else None), messages


def test_frame_layout_is_the_documented_one():
    fb = make_block(1, ch=2, first_seq=7)
    fb.flags[:] = FrameFlag.SYNC | FrameFlag.CALIB
    raw = encode_frames(fb)
    assert len(raw) == frame_size(2) == 24 + 28 * 2
    magic, n, flags, seq, t = struct.unpack_from("<4sHHIQ", raw)
    assert (magic, n, flags, seq, t) == (b"EMA1", 2, 3, 7, 28_000_000)
    vals = np.frombuffer(raw, "<f4", count=14, offset=20).reshape(2, 7)
    assert np.array_equal(vals, fb.to_pos_array()[0], equal_nan=True)
    assert struct.unpack_from("<I", raw, len(raw) - 4)[0] == zlib.crc32(raw[:-4])


def test_message_layout_and_commands():
    raw = encode_message({"type": "ok", "cmd": "START"})
    body = b'{"type":"ok","cmd":"START"}'
    assert raw[:4] == b"EMAJ" and struct.unpack_from("<H", raw, 4)[0] == len(body)
    assert raw[6:-4] == body and struct.unpack("<I", raw[-4:])[0] == zlib.crc32(raw[:-4])
    assert encode_command("INFO") == b"INFO\n"
    with pytest.raises(UsageError, match="unknown EMA1 command"):
        encode_command("RESET")
    with pytest.raises(UsageError, match="exceeds"):
        encode_message({"x": "a" * MAX_MESSAGE})


def test_round_trip_in_one_feed_and_byte_by_byte():
    fb = make_block(40, ch=3)
    msg = {"type": "event", "what": "button", "ü": [1, 2]}
    raw = encode_frames(fb[:20]) + encode_message(msg) + encode_frames(fb[20:])
    for chunks in ([raw], [raw[i : i + 1] for i in range(len(raw))]):
        dec, got, messages = decode_all(chunks)
        assert same_frames(got, fb) and messages == [msg]
        assert dec.bytes_skipped == dec.crc_errors == 0 and dec.pending == 0


def test_bad_crc_frame_is_skipped_and_counted():
    fb = make_block(10, ch=4)
    raw = bytearray(encode_frames(fb))
    size = frame_size(4)
    raw[3 * size + 30] ^= 0x01  # a payload bit of frame 3
    dec, got, _ = decode_all([bytes(raw)])
    assert list(got.seq) == [0, 1, 2, 4, 5, 6, 7, 8, 9]
    assert dec.crc_errors == 1 and dec.bytes_skipped == size
    assert same_frames(got, fb[np.r_[0:3, 4:10]])


def test_garbage_between_frames_is_skipped():
    fb = make_block(6, ch=2)
    a, b = encode_frames(fb[:3]), encode_frames(fb[3:])
    junk = b"\x00EMA\xffEMAJ\x05\x00xyz" + b"EMA1" + b"\x00" * 7
    dec, got, msgs = decode_all([a + junk + b])
    assert same_frames(got, fb) and msgs == []
    assert dec.bytes_skipped == len(junk)


def test_impossible_channel_count_rejected_without_waiting():
    # A header claiming 60000 channels would need 1.7 MB: it is rejected at once.
    bogus = FRAME_MAGIC + struct.pack("<HHIQ", 60000, 0, 0, 0) + b"\x00" * 100
    fb = make_block(3, ch=2)
    dec, got, _ = decode_all([bogus + encode_frames(fb)])
    assert same_frames(got, fb)
    assert dec.bad_headers == 1 and dec.pending == 0


def test_buffer_stays_bounded_on_endless_noise():
    dec = Ema1Decoder()
    rng = np.random.default_rng(1)
    for _ in range(50):
        noise = rng.integers(0, 256, 65536, dtype=np.uint8).tobytes()
        got = dec.feed(noise.replace(b"EMA", b"AME"))
        assert not got.frames
        assert dec.pending <= 3  # at most a possible partial magic
    assert dec.bytes_skipped + dec.pending == dec.bytes_in


def test_message_with_bogus_length_does_not_stall_frames():
    # EMAJ + length 60000 followed by binary frames: not JSON text, rejected early.
    fb = make_block(5, ch=2)
    dec, got, _ = decode_all([b"EMAJ" + struct.pack("<H", 60000) + encode_frames(fb)])
    assert same_frames(got, fb) and dec.pending == 0


def test_message_that_is_not_an_object_is_counted():
    payload = b"[1,2,3]"
    head = b"EMAJ" + struct.pack("<H", len(payload)) + payload
    dec, _, msgs = decode_all([head + struct.pack("<I", zlib.crc32(head))])
    assert msgs == [] and dec.bad_messages == 1


def test_seq_unwraps_across_2_32_and_across_feeds():
    fb = make_block(10, ch=1, first_seq=2**32 - 4)
    raw = encode_frames(fb)
    size = frame_size(1)
    dec, got, _ = decode_all([raw[: 5 * size + 3], raw[5 * size + 3 :]])
    assert list(got.seq) == list(range(2**32 - 4, 2**32 + 6))


def test_device_restart_is_a_backward_jump_not_a_huge_gap():
    a = make_block(3, ch=1, first_seq=1000)
    b = make_block(3, ch=1, first_seq=0)
    _, got, _ = decode_all([encode_frames(a) + encode_frames(b)])
    assert list(got.seq) == [1000, 1001, 1002, 0, 1, 2]


def test_reset_drops_partial_record():
    raw = encode_frames(make_block(2, ch=2))
    dec = Ema1Decoder()
    dec.feed(raw[:-10])
    assert dec.pending == frame_size(2) - 10
    dec.reset()
    assert dec.pending == 0 and dec.bytes_skipped == frame_size(2) - 10
    got = dec.feed(raw[-10:] + raw)
    assert got.n_frames == 2


def test_command_reader_splits_lines():
    r = CommandReader(max_line=8)
    assert r.feed(b"INF") == []
    assert r.feed(b"O\r\nSTART\nST") == ["INFO", "START"]
    assert r.feed(b"OP\n" + b"x" * 20 + b"\nINFO\n") == ["STOP", "INFO"]


# --- corruption: hypothesis and scale ---------------------------------------------
def corrupt(raw: bytes, positions, kinds, values):
    """Apply flips/insertions/deletions at sorted positions; return bytes and touched offsets.

    The touched offsets are in the original stream; an insertion at p sits before byte p.
    """
    out = bytearray()
    last = 0
    for p, kind, v in zip(positions, kinds, values, strict=True):
        out += raw[last:p]
        if kind == 0:  # flip
            out.append(raw[p] ^ (v or 1))
            last = p + 1
        elif kind == 1:  # insertion
            out.append(v)
            last = p
        else:  # deletion
            last = p + 1
    out += raw[last:]
    return bytes(out)


def touched_frames(positions, size):
    return set(int(p) // size for p in positions)


def check_only_touched_lost(fb, raw, positions, kinds, values, chunk):
    size = frame_size(fb.n_channels)
    bad = corrupt(raw, positions, kinds, values)
    chunks = [bad[i : i + chunk] for i in range(0, len(bad), chunk)]
    dec, got, _ = decode_all(chunks)
    # An insertion at a frame boundary (before the frame's first byte) counts as touching
    # that frame only: the frame before it ends intact and must come through.
    touched = touched_frames(positions, size)
    got_seq = set() if got is None else set(got.seq.tolist())
    # Every decoded frame is exactly the original frame with that seq.
    if got is not None:
        assert len(got_seq) == len(got)
        assert same_frames(got, fb[got.seq - fb.seq[0]])
    lost = set(fb.seq.tolist()) - got_seq
    assert lost <= touched
    # Every byte is accounted for: delivered in a frame, skipped, or held as pending.
    assert dec.bytes_skipped + len(got_seq) * size + dec.pending == len(bad) == dec.bytes_in
    return dec, lost, touched


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 40),
    ch=st.integers(1, 8),
    faults=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 2),
                              st.integers(0, 255)), max_size=6),
    chunk=st.sampled_from([1, 7, 64, 1000, 10**6]),
)
def test_faults_lose_only_the_frames_they_touch(n, ch, faults, chunk):
    fb = make_block(n, ch=ch, seed=n)
    raw = encode_frames(fb)
    faults = sorted((int(f * len(raw)), k, v) for f, k, v in faults)
    # at most one fault per byte position, as the corrupt() helper assumes
    faults = [f for i, f in enumerate(faults) if i == 0 or f[0] != faults[i - 1][0]]
    positions = [f[0] for f in faults]
    check_only_touched_lost(fb, raw, positions, [f[1] for f in faults],
                            [f[2] for f in faults], chunk)


def test_faults_at_rate_1e4_over_100k_frames():
    n, ch = 100_000, 16
    fb = make_block(n, ch=ch, seed=3)
    raw = encode_frames(fb)
    rng = np.random.default_rng(4)
    positions = np.unique(np.flatnonzero(rng.random(len(raw)) < 1e-4))
    kinds = rng.integers(0, 3, positions.size)
    values = rng.integers(0, 256, positions.size)
    dec, lost, touched = check_only_touched_lost(fb, raw, positions, kinds, values, 65536)
    # ~4700 faults over 47 MB; nearly every touched frame is lost, none other.
    assert len(touched) > 4000
    assert len(lost) >= 0.99 * len(touched)
    assert dec.crc_errors + dec.bad_headers >= 0.9 * len(lost)  # the rest hit a magic


@settings(max_examples=40, deadline=None)
@given(
    texts=st.lists(st.text(max_size=40), min_size=1, max_size=6),
    flips=st.lists(st.floats(0, 1, exclude_max=True), max_size=3),
    chunk=st.sampled_from([1, 13, 10**6]),
)
def test_messages_between_frames_survive_or_vanish_whole(texts, flips, chunk):
    fb = make_block(len(texts) * 3, ch=2)
    msgs = [{"type": "event", "i": i, "text": t} for i, t in enumerate(texts)]
    raw = b"".join(encode_frames(fb[3 * i : 3 * i + 3]) + encode_message(m)
                   for i, m in enumerate(msgs))
    bad = bytearray(raw)
    for f in flips:
        bad[int(f * len(bad))] ^= 0x10
    dec, got, messages = decode_all([bytes(bad[i : i + chunk]) for i in range(0, len(bad), chunk)])
    # Whatever arrives is exact and in order; nothing is invented.
    assert all(m in msgs for m in messages)
    assert [m["i"] for m in messages] == sorted(m["i"] for m in messages)
    if got is not None:
        assert same_frames(got, fb[got.seq])
    if not flips:
        assert messages == msgs and len(got) == len(fb)


@settings(max_examples=50, deadline=None)
@given(
    start=st.integers(0, 2**32 - 1),
    steps=st.lists(st.integers(-5, 2**20), min_size=1, max_size=60),
    cut=st.integers(0, 60),
)
def test_seq_unwrap_small_and_large_blocks_agree(start, steps, cut):
    true = np.cumsum([start, *steps]).astype(np.int64)
    fb = make_block(len(true), ch=1)
    fb.seq = true
    raw = encode_frames(fb)  # sends seq mod 2**32
    cut = min(cut, len(true)) * frame_size(1)
    _, got, _ = decode_all([raw[:cut], raw[cut:]])
    assert np.array_equal(got.seq, true)


# --- the spec, independently of the encoder ------------------------------------------
def spec_frame(seq, flags, t_ns, values):
    """One data frame built field by field from docs/protocol.md with struct.pack."""
    n = len(values)
    body = b"EMA1" + struct.pack("<HHIQ", n, flags, seq, t_ns)
    for x, y, z, phi, theta, rms, extra in values:
        body += struct.pack("<7f", x, y, z, phi, theta, rms, extra)
    return body + struct.pack("<I", zlib.crc32(body))


def spec_message(obj_text: bytes):
    head = b"EMAJ" + struct.pack("<H", len(obj_text)) + obj_text
    return head + struct.pack("<I", zlib.crc32(head))


def test_hand_built_frames_and_message_decode_as_the_spec_says():
    nan = float("nan")
    a = spec_frame(2**32 - 1, 0b01, 123_456_789_012, [(1.5, -2.25, 3.0, 45.0, -10.0, 7.0, 0.5),
                                                      (nan, nan, nan, 0.0, 0.0, 0.0, 0.0)])
    b = spec_frame(0, 0b10, 123_460_789_012, [(4.0, 5.0, 6.0, -90.0, 89.5, 1.0, -1.0),
                                             (7.0, 8.0, 9.0, 180.0, 0.0, 2.0, 3.0)])
    # a device-side reserved flag bit (bit 5) must not leak into the host's flags
    c = spec_frame(1, 0b100000, 123_464_789_012, [(0.0,) * 7, (1.0,) * 7])
    msg = spec_message('{"type":"event","what":"tr\xe4ger"}'.encode())
    assert len(a) == 24 + 28 * 2
    dec = Ema1Decoder()
    got = dec.feed(a + msg + b + c)
    assert got.messages == [{"type": "event", "what": "tr\xe4ger"}]
    (fb,) = got.frames
    assert list(fb.seq) == [2**32 - 1, 2**32, 2**32 + 1]  # the wrap continues the count
    assert list(fb.device_time_ns) == [123_456_789_012, 123_460_789_012, 123_464_789_012]
    assert list(fb.flags) == [FrameFlag.SYNC, FrameFlag.CALIB, 0]
    np.testing.assert_array_equal(fb.positions[0, 0], [1.5, -2.25, 3.0])
    np.testing.assert_array_equal(fb.angles[0, 0], [45.0, -10.0])
    assert fb.rms[0, 0] == 7.0 and fb.extra[0, 0] == 0.5
    assert np.isnan(fb.positions[0, 1]).all() and not fb.valid()[0, 1]
    np.testing.assert_array_equal(fb.to_pos_array()[1, 1], [7, 8, 9, 180, 0, 2, 3])
    assert dec.bytes_skipped == dec.crc_errors == dec.pending == 0
    # ... and the encoder produces exactly these bytes (bar the reserved bit)
    assert encode_frames(fb[:2]) == a + b


def test_hand_built_frame_with_a_wrong_crc_is_never_yielded():
    good = spec_frame(5, 0, 0, [(1.0,) * 7])
    bad = good[:-4] + struct.pack("<I", zlib.crc32(good[:-4]) ^ 1)
    dec = Ema1Decoder()
    got = dec.feed(bad + good)
    assert [list(b.seq) for b in got.frames] == [[5]] and dec.crc_errors == 1
    assert dec.bytes_skipped == len(bad)


_PIECE = st.one_of(
    st.binary(max_size=200).map(lambda b: ("noise", b)),
    st.tuples(st.integers(0, 0xFFFF), st.binary(max_size=100)).map(  # any channel count
        lambda t: ("noise", FRAME_MAGIC + struct.pack("<H", t[0]) + t[1])),
    st.tuples(st.integers(0, 0xFFFF), st.text(max_size=300)).map(  # any claimed length
        lambda t: ("noise", b"EMAJ" + struct.pack("<H", t[0]) + t[1].encode())),
    st.tuples(st.integers(1, 64), st.integers(0, 2**32 - 1)).map(lambda t: ("frame", t)),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pieces=st.lists(_PIECE, max_size=25), chunk=st.sampled_from([1, 5, 100, 4096, 10**7]))
def test_adversarial_streams_yield_only_sent_frames_with_bounded_buffers(pieces, chunk):
    sent, raw = {}, b""
    for kind, val in pieces:
        if kind == "frame":
            ch, seq = val
            frame = spec_frame(seq, 0, seq * 7, [(float(seq % 1000), 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)]
                               * ch)
            sent[(ch, seq)] = frame
            raw += frame
        else:
            raw += val
    # A bogus header holds back what follows until its claimed length has arrived (at
    # most one record); bytes that cannot be JSON (NUL) end a bogus message at once.
    raw += bytes(frame_size(64))
    dec = Ema1Decoder()
    got = []
    for i in range(0, len(raw), chunk):
        for block in dec.feed(raw[i : i + chunk]).frames:
            got.append(block)
        assert dec.pending <= 10 + MAX_MESSAGE  # at most one incomplete record
    delivered = []
    for block in got:
        for k, s in enumerate((block.seq & 0xFFFFFFFF).tolist()):
            # every frame yielded is byte for byte one that was sent whole
            assert encode_frames(block[k : k + 1]) == sent[(block.n_channels, s)]
            delivered.append((block.n_channels, s))
    # ... and every frame sent whole comes through, whatever noise surrounds it
    assert delivered == [val for kind, val in pieces if kind == "frame"]
    assert dec.messages == 0
    size = sum(frame_size(ch) for ch, _ in delivered)
    assert dec.bytes_skipped + size + dec.pending == len(raw)


def test_a_false_message_header_is_a_bad_header_not_a_crc_error():
    fb = make_block(2, ch=2)
    dec, got, msgs = decode_all([b"EMAJ\x05\x00\x00\x01" + encode_frames(fb)])
    assert same_frames(got, fb) and msgs == []
    assert dec.bad_headers == 1 and dec.crc_errors == 0 and dec.bytes_skipped == 8


# --- chunking: any split of a stream decodes as the whole -------------------------------
def _frame_run(ch, seq0, steps, flags, seed):
    """Frames of ``ch`` channels whose u32 seq takes ``steps`` (wraps, jumps, restarts),
    every one carrying ``flags`` (reserved bits too) under a valid CRC."""
    rng = np.random.default_rng(seed)
    seqs = np.cumsum([seq0, *steps]) % 2**32
    return b"".join(spec_frame(int(s), flags, int(s) * 4_000_000,
                               rng.normal(0, 30, (ch, 7)).tolist()) for s in seqs)


_STREAM_PIECE = st.one_of(
    st.builds(_frame_run, st.integers(1, 5), st.integers(0, 2**32 - 1),
              st.lists(st.one_of(st.just(1), st.integers(-3, 2**31)), max_size=12),
              st.integers(0, 0xFFFF), st.integers(0, 9)),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3).map(encode_message),
    st.binary(max_size=40),
    st.sampled_from([b"EMA", b"EMA1", b"EMAJ", b"EMA1\x00\x00", b"EMA1\xff\x00", b"EMAJ\xff\xff"]),
)


@st.composite
def _damaged_stream(draw):
    """A stream of frame runs, messages and noise, hit by flips, insertions and deletions,
    with the places where it is cut into feeds."""
    raw = bytearray(b"".join(draw(st.lists(_STREAM_PIECE, max_size=12))))
    for _ in range(draw(st.integers(0, 4))):
        if not raw:
            break
        p, kind = draw(st.integers(0, len(raw) - 1)), draw(st.integers(0, 2))
        if kind == 0:
            raw[p] ^= draw(st.integers(1, 255))
        elif kind == 1:
            raw.insert(p, draw(st.integers(0, 255)))
        else:
            del raw[p]
    cuts = sorted(draw(st.lists(st.integers(0, len(raw)), max_size=10)))
    return bytes(raw), cuts


def _feed_each(raw, cuts, fast=True):
    """Per feed: the blocks (every field) and messages; then the counters and pending."""
    dec = Ema1Decoder()
    dec.fast = fast
    feeds = []
    for a, b in zip([0, *cuts], [*cuts, len(raw)], strict=True):
        got = dec.feed(memoryview(raw)[a:b])
        feeds.append(([(fb.seq.tolist(), fb.device_time_ns.tolist(), fb.host_time_ns.tolist(),
                        fb.flags.tolist(), fb.to_pos_array().tobytes()) for fb in got.frames],
                      got.messages))
    return feeds, dec.stats(), dec.pending


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_damaged_stream())
def test_any_chunking_decodes_as_the_whole_stream(stream):
    raw, cuts = stream
    feeds, stats, pending = _feed_each(raw, cuts)
    whole = _feed_each(raw, [])
    # the frames, concatenated, and the messages are those of one feed, and so is every count
    def cat(blocks):
        return ([s for b in blocks for s in b[0]], [f for b in blocks for f in b[3]],
                b"".join(b[4] for b in blocks))
    assert cat([b for f, _ in feeds for b in f]) == cat(whole[0][0][0])
    assert [m for _, ms in feeds for m in ms] == whole[0][0][1]
    assert (stats, pending) == whole[1:]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_damaged_stream())
def test_the_one_pass_path_yields_what_the_record_scan_does(stream):
    # feed by feed: the same blocks (grouped alike), messages, counters and pending
    raw, cuts = stream
    assert _feed_each(raw, cuts, fast=True) == _feed_each(raw, cuts, fast=False)


def test_decoded_blocks_are_the_models_own_arrays():
    fb = make_block(40, ch=3)
    raw = encode_frames(fb)
    dec = Ema1Decoder()
    a = dec.feed(raw[:1000]).frames[0]  # a partial frame held back ...
    b = dec.feed(raw[1000:]).frames[0]  # ... and completed by the next feed
    for block in (a, b):
        assert list(vars(block)) == [f.name for f in dataclasses.fields(FrameBlock)]
        checked = FrameBlock(*(getattr(block, f.name) for f in dataclasses.fields(FrameBlock)))
        for f in dataclasses.fields(FrameBlock):
            mine, theirs = getattr(block, f.name), getattr(checked, f.name)
            assert mine.dtype == theirs.dtype and mine.shape == theirs.shape
            assert mine.flags.writeable
    # each block owns its memory: writing into one changes neither the other nor the decoder
    a.positions[:] = 0
    a.flags |= np.uint16(FrameFlag.GAP_BEFORE)
    assert same_frames(b, fb[len(a):])
    assert same_frames(FrameBlock.concat([dec.feed(raw).frames[0]]), fb)


def test_a_feed_copies_its_bytes_once():
    fb = make_block(4000, ch=16)
    raw = encode_frames(fb)  # 1.9 MB
    dec = Ema1Decoder()
    dec.feed(raw[:100])  # a partial frame is pending: the next feed must join it
    rest = raw[100:]
    tracemalloc.start()
    try:
        got = dec.feed(rest)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert got.n_frames == len(fb)
    # the frames' own storage, and no second copy of the feed beside it
    assert peak < 1.3 * len(raw)
