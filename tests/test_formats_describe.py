"""The recording description through the formats (issue 8, parts 2, 4, 5): what each
writer keeps, what it names in one warning, and the readers' plausibility check."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emacap.errors import FormatError, UsageError
from emacap.formats import read_recording, write_recording
from emacap.formats.est import read_est_recording
from emacap.formats.pos import read_pos, write_pos
from emacap.formats.wave_tsv import STATUS_LOST, read_wave_tsv
from emacap.model import Channel, ChannelRole, FrameBlock, FrameFlag, Recording, SensorLayout
from emacap.recording_info import CoordinateFrame, Interval, MetadataLossWarning, RecordingInfo

DATA = Path(__file__).parent / "data"
TSV = DATA / "ndi_wave" / "Example3.tsv"


def _recording(n_channels: int = 4, n: int = 20, rate: float = 250.0) -> Recording:
    rng = np.random.default_rng(n_channels)
    data = rng.uniform(-80, 80, (n, n_channels, 7)).astype(np.float32)
    return Recording(SensorLayout.generic(n_channels), FrameBlock.from_pos_array(data, rate), rate)


def _described(rec: Recording) -> Recording:
    roles = [ChannelRole.REFERENCE, ChannelRole.ARTICULATOR, ChannelRole.UNUSED]
    rec.layout = SensorLayout(
        "booth A",
        tuple(
            Channel(f"Zunge{i}ä", roles[i % 3], f"Sensor {i}, hinten")
            for i in range(rec.layout.n_channels)
        ),
        "a lab's own layout",
    )
    rec.info = (
        RecordingInfo(
            frame=CoordinateFrame.OCCLUSAL,
            text="Die Birke – grün",
            words=(Interval(0.0, 0.03, "Die"), Interval(0.03, 0.07, "Birke")),
            phones=(Interval(0.0, 0.01, "d"),),
            sync={"method": "pulses", "rate_ratio": 1.0000002},
            calibration={"refs": [0, 3], "frame": "occlusal"},
            sync_channel=1,
        )
        .with_source("/data/s1/0001.pos", "emacap 0.1 capture")
        .with_step("head_correct", {"refs": [0, 3], "max_residual_mm": 2.5})
    )
    return rec


@contextmanager
def _no_loss_warning() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.simplefilter("error", MetadataLossWarning)
        yield


# --- what each format keeps ----------------------------------------------------


@pytest.mark.parametrize("suffix", [".pos", ".mat", ".est"])
def test_full_description_round_trips(tmp_path: Path, suffix: str) -> None:
    rec = _described(_recording())
    out = tmp_path / f"a{suffix}"
    if suffix == ".mat":  # the description all kept; mview has no column for the rms
        with pytest.warns(MetadataLossWarning) as caught:
            write_recording(out, rec)
        assert [str(w.message).split("cannot hold ")[1] for w in caught] == [
            "rms (the fit residual: mview has no column for it); not written"
        ]
    else:
        with _no_loss_warning():
            write_recording(out, rec)
    back = read_recording(out)
    assert back.layout == rec.layout
    assert back.info.frame is CoordinateFrame.OCCLUSAL
    assert back.info.provenance.sources == (str(out), *rec.info.provenance.sources)
    assert back.info.provenance.tool == rec.info.provenance.tool
    assert back.info.provenance.steps == rec.info.provenance.steps
    for key in ("text", "words", "phones", "sync", "calibration", "sync_channel"):
        assert getattr(back.info, key) == getattr(rec.info, key), key
    np.testing.assert_array_equal(back.frames.positions, rec.frames.positions)


_names = st.lists(
    st.text(st.characters(blacklist_categories=("Cs", "Cc")), min_size=1, max_size=8)
    .map(str.strip)
    .filter(bool),
    min_size=1,
    max_size=6,
    unique=True,
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(names=_names, roles=st.data(), frame=st.sampled_from(list(CoordinateFrame)))
def test_pos_v003_keeps_any_names_roles_and_frame(
    tmp_path: Path, names: list[str], roles: st.DataObject, frame: CoordinateFrame
) -> None:
    rs = roles.draw(st.lists(st.sampled_from(list(ChannelRole)), min_size=len(names),
                             max_size=len(names)))  # fmt: skip
    lay = SensorLayout("x", tuple(Channel(n, r) for n, r in zip(names, rs, strict=True)))
    p = tmp_path / "h.pos"
    write_pos(p, np.zeros((1, len(names), 7), np.float32), 250.0, version="V003", layout=lay,
              info=RecordingInfo(frame=frame))  # fmt: skip
    f = read_pos(p)
    assert f.layout is not None and f.layout.names == names
    assert [c.role for c in f.layout] == rs and f.info.frame is frame


def test_utf8_names_are_utf8_in_the_header_not_mojibake(tmp_path: Path) -> None:
    """Issue 8 part 10: UTF-8 sensor names came back as mojibake."""
    p = tmp_path / "u.pos"
    write_pos(p, np.zeros((1, 2, 7), np.float32), 250.0, version="V003",
              extra_fields={"ChannelNames": "Zungenrücken,舌尖"})  # fmt: skip
    assert "ChannelNames=Zungenrücken,舌尖\n".encode() in p.read_bytes()
    f = read_pos(p)
    assert f.header.fields["ChannelNames"] == "Zungenrücken,舌尖"
    assert f.layout is not None and f.layout.names == ["Zungenrücken", "舌尖"]


def test_foreign_non_utf8_header_bytes_round_trip_verbatim(tmp_path: Path) -> None:
    body = b"NumberOfChannels=2\nSamplingFrequencyHz=250\nComment=caf\xe9 \xff\n"
    head = b"AG50xDATA_V003\n" + b"%08d\n" % (24 + len(body) + 2) + body + b"\x00\x1a"
    src = tmp_path / "latin1.pos"
    src.write_bytes(head + np.zeros((3, 2, 7), "<f4").tobytes())
    write_recording(tmp_path / "copy.pos", read_recording(src))
    assert b"Comment=caf\xe9 \xff\n" in (tmp_path / "copy.pos").read_bytes()


def test_v002_warns_once_naming_what_it_loses(tmp_path: Path) -> None:
    rec = _described(_recording())
    with pytest.warns(MetadataLossWarning) as caught:
        write_recording(tmp_path / "a.pos", rec, version="V002")
    assert len(caught) == 1
    msg = str(caught[0].message)
    for item in ("channel names (Zunge0ä", "channel roles", "the coordinate frame (occlusal)",
                 "provenance steps (head_correct)", "the text", "2 word labels", "1 phone labels",
                 "the sync record", "the calibration record", "the sync channel"):  # fmt: skip
        assert item in msg, item
    assert str(tmp_path / "a.pos") in msg
    assert read_pos(tmp_path / "a.pos").header.version == "V002"


def test_v001_warns_once_and_default_version_follows_what_must_be_kept(tmp_path: Path) -> None:
    v001 = read_recording(DATA / "ag50x" / "artk_ag500.pos")
    with _no_loss_warning():
        write_recording(tmp_path / "same.pos", v001)  # nothing to lose: V002, as before
    assert read_pos(tmp_path / "same.pos").header.version == "V002"
    v001.info = v001.info.replace(frame=CoordinateFrame.HEAD)
    with pytest.warns(MetadataLossWarning, match=r"coordinate frame \(head\)") as caught:
        write_recording(tmp_path / "v1.pos", v001, version="V001")
    assert len(caught) == 1
    with _no_loss_warning():
        write_recording(tmp_path / "kept.pos", v001)  # something to keep: V003 by default
    assert read_recording(tmp_path / "kept.pos").frame is CoordinateFrame.HEAD


def test_legacy_coordinate_frame_line_is_read(tmp_path: Path) -> None:
    """Issue 8: headcorrect wrote CoordinateFrame=occlusal, which no reader read back."""
    p = tmp_path / "hc.pos"
    write_pos(p, np.zeros((2, 3, 7), np.float32), 250.0, version="V003",
              extra_fields={"CoordinateFrame": "occlusal", "ChannelNames": "UI,TT,LL"})  # fmt: skip
    rec = read_recording(p)
    assert rec.frame is CoordinateFrame.OCCLUSAL and rec.layout.names == ["UI", "TT", "LL"]
    p.write_bytes(p.read_bytes().replace(b"=occlusal", b"=sideways"))
    with pytest.raises(FormatError, match="CoordinateFrame='sideways': unknown coordinate frame"):
        read_pos(p)


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("ChannelRoles", "articulator,boss,unused", "unknown role"),
        ("ChannelRoles", "articulator", "gives 1 roles"),
        ("EmacapInfo", "{not json", "not JSON"),
        ("EmacapInfo", '{"frame": "up"}', "unknown coordinate frame"),
    ],
)
def test_bad_description_lines_name_file_and_offset(
    tmp_path: Path, key: str, value: str, match: str
) -> None:
    p = tmp_path / "d.pos"
    write_pos(p, np.zeros((1, 3, 7), np.float32), 250.0, version="V003",
              extra_fields={"ChannelNames": "a,b,c", key: value})  # fmt: skip
    with pytest.raises(FormatError, match=match) as ei:
        read_pos(p)
    assert ei.value.path == str(p) and p.read_bytes()[ei.value.offset :].startswith(value.encode())


def test_write_pos_refuses_description_keys_beside_layout_and_info(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="^extra_fields: CoordinateFrame"):
        write_pos(tmp_path / "x.pos", np.zeros((1, 2, 7), np.float32), 250.0, version="V003",
                  extra_fields={"CoordinateFrame": "head"}, info=RecordingInfo())  # fmt: skip


def test_tsv_keeps_s_names_and_warns_for_the_rest(tmp_path: Path) -> None:
    rec = read_recording(TSV)
    with _no_loss_warning():
        write_recording(tmp_path / "same.tsv", rec)  # S1 ... S16: nothing lost
    described = _described(_recording())
    with pytest.warns(MetadataLossWarning, match="channel names .* the text") as caught:
        write_recording(tmp_path / "lost.tsv", described)
    assert len(caught) == 1


# --- TSV: a MeasId gap stays a gap ---------------------------------------------------


def _tsv_rows() -> dict[int, list[str]]:
    lines = TSV.read_text("latin-1").splitlines()
    return {int(float(ln.split("\t")[1])): ln.split("\t") for ln in lines[1:] if ln.strip()}


def test_tsv_measid_gap_becomes_a_nan_frame_at_its_seq() -> None:
    """Issue 8 part 4: MeasId 105 -> 107 in Example3.tsv; no later frame may be early."""
    rows = _tsv_rows()
    missing = sorted(set(range(min(rows), max(rows) + 1)) - set(rows))
    assert missing == [106]  # the file's own gap
    rec = read_wave_tsv(TSV)
    fb = rec.frames
    first = min(rows)
    np.testing.assert_array_equal(fb.seq, np.arange(first, max(rows) + 1))
    k = 106 - first
    assert np.isnan(fb.positions[k]).all() and fb.flags[k + 1] & FrameFlag.GAP_BEFORE
    for seq in (105, 107, max(rows)):  # frames after the gap sit at their own index
        x = float(rows[seq][5])  # Sensor 1 X[mm]
        assert fb.positions[seq - first, 0, 0] == pytest.approx(x, abs=1e-6)
        assert fb.device_time_ns[seq - first] == round(float(rows[seq][0]) * 1e9)
    assert fb.device_time_ns[k - 1] < fb.device_time_ns[k] < fb.device_time_ns[k + 1]
    nd = rec.metadata["ndi_wave"]
    assert (nd["status"][k] == STATUS_LOST).all() and nd["wav_id"][k] == -1
    assert np.isnan(nd["quaternions"][k]).all()


def test_tsv_to_pos_to_tsv_keeps_the_gap(tmp_path: Path) -> None:
    rec = read_recording(TSV)
    write_recording(tmp_path / "w.tsv", rec)
    again = read_recording(tmp_path / "w.tsv")
    np.testing.assert_array_equal(again.frames.seq, rec.frames.seq)
    ids = [
        int(float(ln.split("\t")[1])) for ln in (tmp_path / "w.tsv").read_text().splitlines()[1:]
    ]
    assert 106 not in ids and 105 in ids and 107 in ids  # written as the Wave did: no row
    write_recording(tmp_path / "w.pos", rec)
    pos = read_recording(tmp_path / "w.pos")
    assert len(pos.frames) == len(rec.frames)
    np.testing.assert_array_equal(pos.frames.positions, rec.frames.positions)


# --- plausible or refused ------------------------------------------------------------


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**32 - 1))
def test_random_bytes_of_whole_v001_samples_are_refused(tmp_path: Path, seed: int) -> None:
    """Issue 8 part 5: 16 KiB of random bytes read as V001 with positions around 1e38 mm."""
    blob = np.random.default_rng(seed).bytes(49 * 12 * 7 * 4)  # 16 464 bytes, 49 samples
    p = tmp_path / "random.pos"
    p.write_bytes(blob)
    with pytest.raises(FormatError, match="no articulograph's value") as ei:
        read_pos(p)
    pos = np.frombuffer(blob, "<f4").reshape(49, 12, 7)[:, :, :3]
    nan = np.isnan(pos)
    bad = ~nan & ~(np.abs(pos) <= 2000) | (nan & ~nan.all(axis=2, keepdims=True))
    first = np.flatnonzero(bad.reshape(-1))[0]
    f, c, a = np.unravel_index(first, bad.shape)
    assert ei.value.path == str(p) and ei.value.offset == ((f * 12 + c) * 7 + a) * 4
    with pytest.warns(UserWarning, match="kept as read"):
        assert read_pos(p, lenient=True).n_samples == 49


_ALL = (".pos", ".mat", ".est", ".tsv")


@pytest.mark.parametrize(
    ("value", "suffixes", "match"),
    [
        (2500.0, _ALL, "2500 mm"),
        # A Wave export has no non-finite cells: its writer and reader make them "not tracked".
        (-np.inf, _ALL[:3], "-inf mm"),
        (np.nan, _ALL[:3], "partly NaN"),
    ],
)
def test_implausible_positions_are_refused_in_every_reader(
    tmp_path: Path, value: float, suffixes: tuple[str, ...], match: str
) -> None:
    rec = _recording()
    pos = rec.frames.positions
    pos[7, 2, 1] = value
    for suffix in suffixes:
        out = tmp_path / f"bad{suffix}"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MetadataLossWarning)
            write_recording(out, rec)
        with pytest.raises(FormatError, match=match) as ei:
            read_recording(out)
        assert ei.value.path == str(out) and "sample 7, channel 3" in ei.value.message, suffix
    pos[7, 2, :] = np.nan  # all of x, y, z: an untracked sensor, the documented convention
    write_pos(tmp_path / "ok.pos", rec.frames, 250.0)
    assert np.isnan(read_recording(tmp_path / "ok.pos").frames.positions[7, 2]).all()


def test_est_offset_is_the_bad_frame_row(tmp_path: Path) -> None:
    rec = _recording()
    rec.frames.positions[5, 0, 0] = 1e30
    write_recording(tmp_path / "b.est", rec)
    with pytest.raises(FormatError) as ei:
        read_est_recording(tmp_path / "b.est")
    blob = (tmp_path / "b.est").read_bytes()
    rows = blob[blob.index(b"EST_Header_End\n") + 15 :].split(b"\n")
    assert ei.value.offset == blob.index(rows[5])


def test_est_track_without_z_is_not_partly_nan(tmp_path: Path) -> None:
    from emacap.formats.est import EstTrack, track_to_recording

    t = EstTrack(np.arange(4) / 100.0, np.ones((4, 2), np.float32), np.zeros(4, bool),
                 ["TT_X", "TT_Y"])  # fmt: skip
    assert np.isnan(track_to_recording(t).frames.positions[:, 0, 2]).all()


@pytest.mark.parametrize("rate", [0.5, 10_001.0, np.inf])
@pytest.mark.filterwarnings("ignore::emacap.recording_info.MetadataLossWarning")  # mview: rms
def test_rates_outside_1_to_10000_hz_are_refused(tmp_path: Path, rate: float) -> None:
    with pytest.raises(UsageError, match="^rate_hz: sampling rate"):
        write_pos(tmp_path / "r.pos", np.zeros((1, 2, 7), np.float32), rate)
    rec = _recording(rate=250.0)
    write_recording(tmp_path / "r.mat", rec)
    import scipy.io

    m = scipy.io.loadmat(tmp_path / "r.mat")
    for e in m["r"].ravel():
        e["SRATE"] = np.array([[rate]])
    scipy.io.savemat(tmp_path / "r.mat", {"r": m["r"]})
    with pytest.raises(FormatError, match="outside 1-10000 Hz"):
        read_recording(tmp_path / "r.mat")


_values = st.sampled_from(
    [0.0, -0.0, 12.5, -150.0, 2000.0, -2000.0, float(np.nextafter(np.float32(2000), np.float32(3000))),
     -1e38, 3e38, np.inf, -np.inf, np.nan]
)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(
    cells=st.lists(st.lists(_values, min_size=3, max_size=3), min_size=1, max_size=40),
    untracked=st.lists(st.booleans(), min_size=40, max_size=40),
)
def test_first_implausible_agrees_with_the_plain_rule(
    cells: list[list[float]], untracked: list[bool]
) -> None:
    from emacap.formats import _describe

    pos = (
        np.array(cells, np.float32).reshape(-1, 2, 3)
        if len(cells) % 2 == 0
        else (np.array(cells, np.float32).reshape(-1, 1, 3))
    )
    flat = pos.reshape(-1, 3)
    flat[np.array(untracked[: len(flat)])] = np.nan  # whole untracked sensors are fine
    nan = np.isnan(pos)
    with np.errstate(invalid="ignore"):
        bad = (nan & ~nan.all(axis=2, keepdims=True)) | (~nan & ~(np.abs(pos) <= 2000.0))
    expected = None if not bad.any() else tuple(int(i) for i in np.unravel_index(
        np.flatnonzero(bad.reshape(-1))[0], bad.shape))  # fmt: skip
    old = _describe._CHECK_VALUES
    try:
        _describe._CHECK_VALUES = 3 * pos.shape[1] * 3  # several blocks
        assert _describe.first_implausible(pos) == expected
    finally:
        _describe._CHECK_VALUES = old


def _plain_first_implausible_sample(values: np.ndarray) -> tuple[int, int, int] | None:
    """The documented rule, written plainly over the whole array: the first implausible
    position in file order, else the first implausible angle or rms."""

    def first(mask: np.ndarray, column: int) -> tuple[int, int, int] | None:
        if not mask.any():
            return None
        f, c, k = np.unravel_index(np.flatnonzero(mask.reshape(-1))[0], mask.shape)
        return int(f), int(c), column + int(k)

    pos = values[:, :, :3]
    nan = np.isnan(pos)
    with np.errstate(invalid="ignore"):
        bad = (nan & ~nan.all(axis=2, keepdims=True)) | (~nan & ~(np.abs(pos) <= 2000.0))
        wrong = np.abs(values[:, :, 3:6]) > np.array([2000.0, 2000.0, 100_000.0])
    return first(bad, 0) or first(wrong, 3)


_f32 = np.float32
_special = st.sampled_from(
    [np.nan, np.inf, -np.inf, 2000.0, -2000.0, float(np.nextafter(_f32(2000), _f32(3000))),
     -float(np.nextafter(_f32(2000), _f32(3000))), 2500.0, 1e5, -1e5,
     float(np.nextafter(_f32(1e5), _f32(2e5))), 3e38, -1e30, -0.0]
)  # fmt: skip


_partly = st.sampled_from([(0,), (1,), (2,), (0, 1), (0, 2), (1, 2)])


@settings(max_examples=400, deadline=None)
@given(
    data=st.data(),
    n=st.integers(1, 30),
    ch=st.integers(1, 4),
    block=st.integers(1, 60),
    seed=st.integers(0, 2**32 - 1),
)
def test_first_implausible_sample_agrees_with_the_plain_rule(
    tmp_path_factory: pytest.TempPathFactory,
    data: st.DataObject,
    n: int,
    ch: int,
    block: int,
    seed: int,
) -> None:
    """Issue 18: the one-pass check of a ``.pos``'s samples (two reductions and a NaN
    mask per block) finds what the plain rule finds: same frame, channel and value,
    over blocks of any size, in an array and in a file, with whole and partly NaN
    positions, infinities and values just beyond each limit in any column, extra
    unchecked."""
    from emacap.formats import _describe

    values = np.random.default_rng(seed).uniform(-1999, 1999, (n, ch, 7)).astype(np.float32)
    cells = values.reshape(-1, 7)
    for i in data.draw(st.lists(st.integers(0, n * ch - 1), max_size=6)):
        cells[i, :3] = np.nan  # an untracked sensor: plausible
    for i, axes in data.draw(st.lists(st.tuples(st.integers(0, n * ch - 1), _partly), max_size=2)):
        cells[i, list(axes)] = np.nan
    for columns, most in ((st.integers(0, 2), 2), (st.integers(3, 6), 4)):  # x y z, the rest
        cell = st.tuples(st.integers(0, n * ch - 1), columns, _special)
        for i, k, v in data.draw(st.lists(cell, max_size=most)):
            cells[i, k] = v
    expected = _plain_first_implausible_sample(values)
    old = _describe._CHECK_VALUES
    try:
        _describe._CHECK_VALUES = block
        assert _describe.first_implausible_sample(values) == expected
        stored = tmp_path_factory.getbasetemp() / "samples.bin"
        stored.write_bytes(b"header" + values.astype("<f4").tobytes())
        assert _describe.first_implausible_in_file(stored, 6, values.shape) == expected
        pos = _plain_first_implausible_sample(
            np.concatenate([values[:, :, :3], np.zeros((n, ch, 4), np.float32)], axis=2)
        )
        assert _describe.first_implausible(values[:, :, :3]) == pos  # a strided view
        assert _describe.first_implausible(values[:, :, :3].copy()) == pos  # contiguous
    finally:
        _describe._CHECK_VALUES = old


def test_partly_nan_positions_in_a_run_of_three_values_are_refused() -> None:
    """y, z of one sensor and x of the next are three NaN in a row, not a triple."""
    from emacap.formats._describe import first_implausible

    pos = np.zeros((4, 2, 3), np.float32)
    pos[1, 0, 1:] = pos[1, 1, 0] = np.nan
    assert first_implausible(pos) == (1, 0, 1)
    pos[1, 0, 0] = np.nan  # now sensor 0 is untracked, sensor 1 partly NaN
    assert first_implausible(pos) == (1, 1, 0)


def test_a_file_shorter_than_its_samples_is_an_error_naming_file_and_offset(
    tmp_path: Path,
) -> None:
    from emacap.formats._describe import first_implausible_in_file

    p = tmp_path / "cut.bin"
    p.write_bytes(b"hdr" + np.zeros((5, 2, 7), "<f4").tobytes())
    assert first_implausible_in_file(p, 3, (5, 2, 7)) is None
    with pytest.raises(FormatError, match="shorter than when it was opened") as ei:
        first_implausible_in_file(p, 3, (6, 2, 7))
    assert ei.value.path == str(p) and ei.value.offset == 3 + 5 * 2 * 7 * 4


def test_a_layout_file_with_repeated_names_is_an_error_naming_it(tmp_path: Path) -> None:
    (tmp_path / "dup.json").write_text(
        '{"name": "dup", "channels": [{"name": "TT"}, {"name": "TT"}]}', "utf-8"
    )
    write_pos(tmp_path / "a.pos", np.zeros((1, 2, 7), np.float32), 250.0)
    with pytest.raises(FormatError, match=r"dup\.json: .*duplicate channel names TT"):
        read_recording(tmp_path / "a.pos", layout=tmp_path / "dup.json")


# NUL: MATLAB char arrays as numpy reads them cannot end in one (see the NUL test below).
_text = st.text(
    st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=30
)
_interval = st.tuples(st.floats(0, 5), st.floats(0, 5), _text).map(
    lambda t: Interval(min(t[0], t[1]), max(t[0], t[1]), t[2])
)


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    frame=st.sampled_from(list(CoordinateFrame)),
    text=st.none() | _text,
    words=st.lists(_interval, max_size=4).map(tuple),
    step_params=st.dictionaries(st.text(min_size=1, max_size=8), st.integers() | _text, max_size=3),
    roles=st.lists(st.sampled_from(list(ChannelRole)), min_size=3, max_size=3),
)
def test_description_survives_pos_mat_est_pos(
    tmp_path: Path,
    frame: CoordinateFrame,
    text: str | None,
    words: tuple[Interval, ...],
    step_params: dict,
    roles: list[ChannelRole],
) -> None:
    rec = _recording(3)
    chans = tuple(Channel(n, r) for n, r in zip(["UI", "TT", "LL"], roles, strict=True))
    rec.layout = SensorLayout("chain", chans)
    rec.info = RecordingInfo(frame=frame, text=text, words=words).with_step("x", step_params)
    for suffix in (".pos", ".mat", ".est", ".pos"):
        if suffix == ".mat" and np.isfinite(rec.frames.rms).any():
            with pytest.warns(MetadataLossWarning, match=r"cannot hold rms \(the fit residual"):
                write_recording(tmp_path / f"c{suffix}", rec)
        else:
            with _no_loss_warning():
                write_recording(tmp_path / f"c{suffix}", rec)
        rec = read_recording(tmp_path / f"c{suffix}")
    assert [c.role for c in rec.layout] == roles and rec.layout.names == ["UI", "TT", "LL"]
    assert rec.info.frame is frame and rec.info.words == words
    assert (rec.info.text or None) == (text or None)  # mview's SENTENCE has no "no text"
    assert rec.info.provenance.steps[0].params == step_params


def test_mview_names_the_nul_characters_it_cannot_keep(tmp_path: Path) -> None:
    rec = _recording(2)
    rec.info = rec.info.replace(text="a\x00", words=(Interval(0, 1, "\x00"),))
    with pytest.warns(MetadataLossWarning, match="NUL characters") as caught:
        write_recording(tmp_path / "n.mat", rec)
    assert len(caught) == 1
    with _no_loss_warning():
        write_recording(tmp_path / "n.pos", rec)  # JSON escapes them
    assert read_recording(tmp_path / "n.pos").info.words == rec.info.words


def test_mview_names_the_rms_and_the_audio_channels_it_cannot_keep(tmp_path: Path) -> None:
    rec = _recording(2)
    assert np.isfinite(rec.frames.rms).any()
    rec.audio = np.zeros((4800, 2), np.float32)  # speech and the sync pulse
    rec.audio_rate_hz = 48000.0
    with pytest.warns(MetadataLossWarning) as caught:
        write_recording(tmp_path / "r.mat", rec)
    (msg,) = [str(w.message) for w in caught]
    assert "rms (the fit residual" in msg and "audio channels 2-2" in msg
    back = read_recording(tmp_path / "r.mat")
    assert np.isnan(back.frames.rms).all() and back.audio is not None and back.audio.shape[1] == 1


def test_float_audio_reaches_a_trial_wav_bit_for_bit_and_formats_without_audio_say_so(
        tmp_path: Path) -> None:  # fmt: skip
    rec = _recording(2)
    rng = np.random.default_rng(0)
    rec.audio = rng.uniform(-0.9, 0.9, (4800, 2)).astype(np.float32)  # not 16-bit values
    rec.audio_rate_hz = 48000.0
    with _no_loss_warning():
        write_recording(tmp_path / "f.pos", rec)
    back = read_recording(tmp_path / "f.pos")
    assert back.audio is not None and np.array_equal(back.audio, rec.audio)
    for name in ("f.est", "f.tsv"):
        with pytest.warns(MetadataLossWarning) as caught:
            write_recording(tmp_path / name, rec)
        assert len(caught) == 1 and str(caught[0].message).endswith("audio; not written"), name
