"""AG50x .pos reading and writing: golden files, bad input, header parser properties."""

from __future__ import annotations

import os
import stat
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from emacap.errors import FormatError, UsageError
from emacap.formats.pos import (
    MAX_CHANNELS,
    PosWriter,
    build_header,
    read_header,
    read_pos,
    write_pos,
)
from emacap.model import FrameBlock, SensorLayout

AG50X = Path(__file__).parent / "data" / "ag50x"


def _table(name: str) -> tuple[list[str], np.ndarray]:
    lines = (AG50X / name).read_text().splitlines()
    return lines[0].split("\t"), np.loadtxt(AG50X / name, skiprows=1, dtype=np.float64, ndmin=2)


@pytest.mark.parametrize(
    ("stem", "version", "channels", "rate"),
    [("artk_ag501", "V002", 16, 250.0), ("artk_ag500", "V001", 12, 200.0)],
)
def test_golden_files_read_exactly(stem: str, version: str, channels: int, rate: float) -> None:
    f = read_pos(AG50X / f"{stem}.pos")
    cols, table = _table(f"{stem}.txt")
    assert f.header.version == version
    assert f.n_channels == channels and f.rate_hz == rate
    assert f.n_samples == table.shape[0] == 10
    assert cols[:7] == ["Ch1_X", "Ch1_Y", "Ch1_Z", "Ch1_phi", "Ch1_theta", "Ch1_RMS", "Ch1_Extra"]
    assert len(cols) == channels * 7
    np.testing.assert_array_equal(f.data.reshape(f.n_samples, -1), table.astype(np.float32))
    assert f.duration_s == pytest.approx(10 / rate)


def test_golden_v002_header_fields_and_memmap() -> None:
    f = read_pos(AG50X / "artk_ag501.pos")
    assert f.header.header_size == 70
    assert f.header.fields == {"NumberOfChannels": "16", "SamplingFrequencyHz": "250"}
    assert isinstance(f.data, np.memmap) and f.data.dtype == np.dtype("<f4")
    assert f.data.shape == (10, 16, 7)


def test_frames_are_views_with_sample_index_seq() -> None:
    f = read_pos(AG50X / "artk_ag501.pos")
    fb = f.frames()
    assert np.shares_memory(fb.positions, f.data)
    assert np.shares_memory(fb.rms, f.data)
    np.testing.assert_array_equal(fb.seq, np.arange(10))
    assert fb.device_time_ns[1] == 4_000_000  # 250 Hz
    np.testing.assert_array_equal(fb.positions[2, 3], f.data[2, 3, :3])
    np.testing.assert_array_equal(fb.angles[2, 3], f.data[2, 3, 3:5])
    assert fb.rms[2, 3] == f.data[2, 3, 5] and fb.extra[2, 3] == f.data[2, 3, 6]


def test_to_recording_with_layout(medina_layout: SensorLayout) -> None:
    rec = read_pos(AG50X / "artk_ag501.pos", layout="medina2022").to_recording()
    assert rec.layout == medina_layout
    assert rec.rate_hz == 250.0 and len(rec.frames) == 10
    assert rec.metadata["pos_version"] == "V002"
    with pytest.raises(UsageError, match="16"):
        read_pos(AG50X / "artk_ag500.pos").to_recording("medina2022")
    assert read_pos(AG50X / "artk_ag500.pos").to_recording().layout.names[-1] == "Ch12"


@pytest.mark.parametrize("stem,version", [("artk_ag501", "V002"), ("artk_ag500", "V001")])
def test_write_reproduces_golden_bytes(tmp_path: Path, stem: str, version: str) -> None:
    src = read_pos(AG50X / f"{stem}.pos")
    out = tmp_path / "out.pos"
    write_pos(out, src.frames(), src.rate_hz, version=version)
    assert out.read_bytes() == (AG50X / f"{stem}.pos").read_bytes()
    assert not [p for p in tmp_path.iterdir() if p.name != "out.pos"]  # no temp file left


def test_written_files_get_umask_permissions_not_0600(tmp_path: Path) -> None:
    from emacap.formats.wav import write_wav

    old = os.umask(0o022)
    try:
        write_pos(tmp_path / "a.pos", np.zeros((2, 2, 7), np.float32), 250.0)
        write_wav(tmp_path / "a.wav", np.zeros((10, 2), np.float32), 48000)
    finally:
        os.umask(old)
    for name in ("a.pos", "a.wav"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name


def test_v003_extras_round_trip(tmp_path: Path) -> None:
    data = np.random.default_rng(1).normal(size=(5, 3, 7)).astype(np.float32)
    extra = {"Comment": " lab 2 = booth A ", "Subject": "[F01, session 2]"}
    write_pos(tmp_path / "a.pos", data, 1250.0, version="V003", extra_fields=extra)
    f = read_pos(tmp_path / "a.pos")
    assert f.header.version == "V003" and f.rate_hz == 1250.0
    assert list(f.header.fields) == ["NumberOfChannels", "SamplingFrequencyHz", *extra]
    assert f.header.fields["Comment"] == " lab 2 = booth A "
    np.testing.assert_array_equal(f.data, data)


@pytest.mark.parametrize(
    ("names", "expected"),
    [
        (None, "generic"),
        (",".join(SensorLayout.builtin("medina2022").names), "medina2022"),
        ("TT,TB,TD", "ChannelNames"),
    ],
)
def test_channel_names_header_names_the_layout(
    tmp_path: Path, names: str | None, expected: str
) -> None:
    n = 16 if expected == "medina2022" else 3
    extra = {} if names is None else {"ChannelNames": names}
    write_pos(tmp_path / "a.pos", np.zeros((2, n, 7), np.float32), 250.0, version="V003",
              extra_fields=extra)  # fmt: skip
    lay = read_pos(tmp_path / "a.pos").to_recording().layout
    assert lay.name == expected
    if expected == "medina2022":
        assert lay == SensorLayout.builtin("medina2022")  # roles too: UI is a reference
    elif expected == "ChannelNames":
        assert lay.names == ["TT", "TB", "TD"]
    given = SensorLayout.generic(n)
    assert read_pos(tmp_path / "a.pos").to_recording(given).layout is given  # a layout wins


@pytest.mark.parametrize(
    ("names", "match"), [("TT,TB", "names 2 channels, the file has 3"), ("TT,TT,TD", "distinct")]
)
def test_channel_names_that_do_not_fit_are_an_error_naming_file_and_offset(
    tmp_path: Path, names: str, match: str
) -> None:
    """Issue 8: a layout that does not fit (wrong count, repeated names) was silently ignored."""
    write_pos(tmp_path / "a.pos", np.zeros((2, 3, 7), np.float32), 250.0, version="V003",
              extra_fields={"ChannelNames": names})  # fmt: skip
    e = _error(tmp_path, (tmp_path / "a.pos").read_bytes())
    assert match in e.message
    blob = (tmp_path / "a.pos").read_bytes()
    assert blob[e.offset :].startswith(names.encode())  # the offset of the value itself


def test_given_layout_that_does_not_fit_names_the_parameter_and_file(tmp_path: Path) -> None:
    write_pos(tmp_path / "a.pos", np.zeros((2, 3, 7), np.float32), 250.0)
    with pytest.raises(UsageError, match=r"^layout: 'medina2022' has 16 channels, .*a\.pos has 3"):
        read_pos(tmp_path / "a.pos", layout="medina2022")


def test_fractional_rate_round_trips(tmp_path: Path) -> None:
    write_pos(tmp_path / "a.pos", np.zeros((1, 2, 7), np.float32), 199.97)
    assert read_pos(tmp_path / "a.pos").rate_hz == 199.97


def test_pos_writer_appends_and_is_readable_before_close(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    chunks = [rng.normal(size=(n, 16, 7)).astype(np.float32) for n in (3, 0, 7, 1)]
    path = tmp_path / "live.pos"
    with PosWriter(path, 16, 250.0) as w:
        w.write(chunks[0])
        w.flush()
        assert read_pos(path).n_samples == 3  # a reader sees a valid file mid-recording
        w.write(FrameBlock.from_pos_array(chunks[1]))
        w.write(FrameBlock.from_pos_array(chunks[2]))
        w.write(chunks[3])
        assert w.n_samples == 11
    assert w.closed
    np.testing.assert_array_equal(read_pos(path).data, np.concatenate(chunks))
    with pytest.raises(UsageError, match="closed"):
        w.write(chunks[0])
    with (
        PosWriter(tmp_path / "b.pos", 16, 250.0) as w2,
        pytest.raises(UsageError, match="channels"),
    ):
        w2.write(np.zeros((1, 12, 7), np.float32))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"version": "V004"}, "^version: 'V004'"),  # the parameter, not --version
        ({"version": "V001"}, "^version: V001 .*12"),
        ({"extra_fields": {"NumberOfChannels": "3"}}, "NumberOfChannels"),
        ({"extra_fields": {"bad=key": "x"}}, "cannot be written"),
        ({"extra_fields": {"k": "line\nbreak"}}, "cannot be written"),
    ],
)
def test_write_rejects_bad_options(tmp_path: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(UsageError, match=match):
        write_pos(tmp_path / "x.pos", np.zeros((1, 16, 7), np.float32), 250.0, **kwargs)
    assert not list(tmp_path.iterdir())


# --- bad input ---------------------------------------------------------------


def _error(tmp_path: Path, content: bytes, **kw: bool) -> FormatError:
    p = tmp_path / "bad.pos"
    p.write_bytes(content)
    with pytest.raises(FormatError) as ei:
        read_pos(p, **kw)
    assert ei.value.path == str(p)
    assert str(p) in str(ei.value) and "byte" in str(ei.value)
    return ei.value


def _v002(lines: bytes) -> bytes:
    """A V002 header of these lines with a correct size field, and no data."""
    return b"AG50xDATA_V002\n" + b"%08d\n" % (24 + len(lines) + 2) + lines + b"\x00\x1a"


GOLD = (AG50X / "artk_ag501.pos").read_bytes()


@pytest.mark.parametrize(
    "content,offset,match",
    [
        (b"", 0, "empty"),
        (b"AG50xDA", 7, "truncated"),
        (GOLD[:20], 20, "truncated"),
        (b"AG50xDATA_V009\n00000070\n", 0, "wrong magic"),
        (b"Hello, this is not a pos file\n" * 20, 0, "wrong magic"),
        (b"AG50xDATA_V002\n0000x070\n" + GOLD[24:], 15, "not 8 digits"),
        (GOLD[:60], 15, "past end of file"),
        (b"AG50xDATA_V002\n00000010\n" + GOLD[24:], 15, "smaller than its own lines"),
        (b"AG50xDATA_V002\n00000050\n" + GOLD[24:], 50, "smaller than its own lines"),
        (b"AG50xDATA_V002\n00000044\n" + GOLD[24:], 44, "smaller than its own lines"),
        (GOLD[:-5], 70 + 9 * 448, "not a whole number"),
        (GOLD[:3000], 70 + 6 * 448, "not a whole number"),
        (_v002(b"NumberOfChannels=0\nSamplingFrequencyHz=250\n"), 41, "1..64"),
        (_v002(b"NumberOfChannels=65\nSamplingFrequencyHz=250\n"), 41, "1..64"),
        (_v002(b"NumberOfChannels=sixteen\nSamplingFrequencyHz=250\n"), 41, "1..64"),
        (_v002(b"NumberOfChannels=2\nSamplingFrequencyHz=fast\n"), 63, "positive number"),
        (_v002(b"NumberOfChannels=2\nSamplingFrequencyHz=nan\n"), 63, "positive number"),
        (_v002(b"NumberOfChannels=2\nSamplingFrequencyHz=0\n"), 63, "positive number"),
        (_v002(b"NumberOfChannels=2\nSamplingFrequencyHz=0.5\n"), 63, "outside 1-10000 Hz"),
        (_v002(b"NumberOfChannels=2\nSamplingFrequencyHz=10001\n"), 63, "outside 1-10000 Hz"),
        (_v002(b"NumberOfChannels=2\n"), 24, "SamplingFrequencyHz"),
        (_v002(b"NumberOfChannels=2\nno equals sign\nSamplingFrequencyHz=1\n"), 43, "key=value"),
        (_v002(b"NumberOfChannels=2\nNumberOfChannels=3\nSamplingFrequencyHz=1\n"), 43, "repeated"),
        (np.zeros(100, "<f4").tobytes(), 336, "not a whole number"),  # V001, 400 bytes
    ],
)
def test_bad_input_names_file_and_offset(
    tmp_path: Path, content: bytes, offset: int, match: str
) -> None:
    e = _error(tmp_path, content)
    assert match in e.message
    assert e.offset == offset


def test_lenient_drops_partial_sample_with_warning(tmp_path: Path) -> None:
    p = tmp_path / "cut.pos"
    p.write_bytes(GOLD[:-5])
    with pytest.warns(UserWarning, match="partial sample"):
        f = read_pos(p, lenient=True)
    assert f.n_samples == 9
    np.testing.assert_array_equal(f.data, read_pos(AG50X / "artk_ag501.pos").data[:9])


def test_header_only_file_has_zero_samples(tmp_path: Path) -> None:
    p = tmp_path / "empty.pos"
    write_pos(p, np.zeros((0, 4, 7), np.float32), 100.0)
    f = read_pos(p)
    assert f.n_samples == 0 and f.data.shape == (0, 4, 7) and len(f.frames()) == 0


def test_missing_file_is_format_error(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="cannot read"):
        read_pos(tmp_path / "nope.pos")


# --- header parser properties ------------------------------------------------

_key_chars = st.characters(min_codepoint=1, max_codepoint=255, blacklist_characters="\n\x1a=")
_val_chars = st.characters(min_codepoint=1, max_codepoint=255, blacklist_characters="\n\x1a")
_extra = st.dictionaries(
    st.text(_key_chars, min_size=1, max_size=20).filter(
        lambda k: k not in ("NumberOfChannels", "SamplingFrequencyHz")
    ),
    st.text(_val_chars, max_size=40),
    max_size=6,
)
_rates = st.one_of(
    st.integers(1, 10_000).map(float),
    st.floats(1.0, 10_000.0, allow_nan=False, allow_infinity=False),
)


def test_build_header_names_the_version_parameter() -> None:
    with pytest.raises(UsageError, match="^version: 'V001' has no header"):
        build_header("V001", {})


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(
    version=st.sampled_from(["V002", "V003"]),
    n_channels=st.integers(1, MAX_CHANNELS),
    rate=_rates,
    extra=_extra,
    n_samples=st.integers(0, 3),
)
def test_header_round_trip(
    version: str, n_channels: int, rate: float, extra: dict[str, str], n_samples: int
) -> None:
    fields = {"NumberOfChannels": str(n_channels), "SamplingFrequencyHz": repr(rate), **extra}
    head = build_header(version, fields)
    data = np.arange(n_samples * n_channels * 7, dtype="<f4").tobytes()
    blob = head + data
    h = read_header("mem.pos", blob, len(blob))
    assert h.version == version
    assert h.n_channels == n_channels
    assert h.rate_hz == rate
    assert h.header_size == len(head)
    assert h.fields == fields and list(h.fields) == list(fields)


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(
    prefix=st.sampled_from([b"", b"AG50xDATA_V002\n", b"AG50xDATA_V003\n000000", GOLD[:40]]),
    body=st.binary(max_size=600),
)
def test_random_bytes_raise_only_format_error(tmp_path_factory, prefix: bytes, body: bytes) -> None:
    p = tmp_path_factory.mktemp("fuzz") / "f.pos"
    p.write_bytes(prefix + body)
    for lenient in (False, True):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                f = read_pos(p, lenient=lenient)
        except FormatError as e:
            assert e.path == str(p)
            continue
        assert 1 <= f.n_channels <= MAX_CHANNELS and f.rate_hz > 0
        assert f.header.header_size + f.n_samples * f.n_channels * 28 <= p.stat().st_size
        f.frames()


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
@given(
    n_channels=st.integers(1, MAX_CHANNELS),
    extra=_extra,
    n_samples=st.integers(0, 2),
    cut=st.floats(0.0, 1.0, exclude_max=True),
)
def test_any_cut_inside_header_or_sample_is_a_format_error_within_the_file(
    n_channels: int, extra: dict[str, str], n_samples: int, cut: float
) -> None:
    """A file cut short anywhere before its end (not on a sample boundary) never parses."""
    head = build_header("V003", {"NumberOfChannels": str(n_channels),
                                 "SamplingFrequencyHz": "250", **extra})  # fmt: skip
    sample = n_channels * 28
    blob = head + bytes(n_samples * sample)
    size = int(cut * len(blob))
    if size >= len(head) and (size - len(head)) % sample == 0:
        return  # a whole number of samples: a valid, shorter file
    try:
        read_header("cut.pos", blob[:size], size)
    except FormatError as e:
        assert e.path == "cut.pos" and e.offset is not None and 0 <= e.offset <= size
        return
    # The header survived: the data must then be a partial sample, caught when mapped.
    assert size > len(head) and (size - len(head)) % sample


@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow])
@given(where=st.integers(0, 69), byte=st.integers(0, 255))
@example(where=41, byte=0x1C)  # NumberOfChannels="\x1c6": re's \s matched it, int() did not
@example(where=64, byte=0x1F)  # SamplingFrequencyHz="\x1f50"
def test_one_changed_header_byte_parses_to_the_same_or_fails_cleanly(
    tmp_path_factory, where: int, byte: int
) -> None:
    blob = bytearray(GOLD)
    blob[where] = byte
    p = tmp_path_factory.mktemp("flip") / "f.pos"
    p.write_bytes(bytes(blob))
    try:
        f = read_pos(p)
    except FormatError as e:
        assert e.path == str(p) and e.offset is not None and 0 <= e.offset <= len(blob)
        return
    # Accepted (e.g. another rate digit): the header and whole samples fill the file.
    # (Without the magic it would be V001, but 4550 bytes are not whole 12-channel samples.)
    assert f.header.version in ("V002", "V003")
    assert f.header.header_size + f.n_samples * f.n_channels * 28 == len(blob)
