"""The streamed mview writer against the savemat writer it replaced, and SOURCE never empty.

``_savemat`` below is ``write_mview`` as it was before it streamed (the struct
built whole, then ``scipy.io.savemat``), but for SOURCE, which every element now
carries (issue 20 item 4). The streamed file must be that file uncompressed, byte
for byte but the header's date, and read back (by scipy and by emacap) as the
compressed file of today does.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emacap.formats import read_recording, write_recording
from emacap.formats._describe import KEY_INFO, description_fields
from emacap.formats.mview import INFO_VAR, MVIEW_FIELDS, read_mview, write_mview
from emacap.model import Channel, FrameBlock, Recording, SensorLayout
from emacap.recording_info import Interval, RecordingInfo

MAT = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"
HEADER_TEXT = 116  # the header's description, which holds the date


def _savemat(path: Path, rec: Recording, source: str, *, compress: bool) -> None:
    """The reference: the mview struct as numpy object arrays, written by scipy."""

    def segments(segs: tuple[Interval, ...]) -> np.ndarray:
        out = np.empty((1, len(segs)), dtype=[("LABEL", "O"), ("OFFS", "O")])
        for i, s in enumerate(segs):
            out[0, i] = (s.label, np.array([[s.start_s, s.end_s]], np.float64))
        return out

    def labels(items: list[dict[str, Any]]) -> np.ndarray:
        out = np.empty(
            (1, len(items)), dtype=[(k, "O") for k in ("NAME", "OFFSET", "VALUE", "HOOK")]
        )
        for i, lab in enumerate(items):
            vals = [np.zeros((0, 0)) if lab.get(k) is None else float(lab[k])
                    for k in ("offset_ms", "value_ms")]  # fmt: skip
            out[0, i] = (str(lab["name"]), *vals, np.zeros((0, 0)))
        return out

    fb, info, empty = rec.frames, rec.info, np.zeros((1, 0))
    described = (info.text or "", segments(info.words), segments(info.phones))
    elems: list[tuple[Any, ...]] = []
    if rec.audio is not None:
        sig = np.asarray(rec.audio, np.float32)[:, :1]
        elems.append(("AUDIO", float(rec.audio_rate_hz or 0), sig, source, *described,
                      labels(list(rec.metadata.get("labels", [])))))  # fmt: skip
    for i, ch in enumerate(rec.layout.channels):
        sig = np.concatenate([fb.positions[:, i], fb.angles[:, i], fb.extra[:, i, None]], axis=1)
        three = described if not elems else (empty, empty, empty)
        elems.append((ch.name, float(rec.rate_hz), sig.astype(np.float32), source, *three, empty))
    arr = np.empty((1, len(elems)), dtype=[(f, "O") for f in MVIEW_FIELDS])
    for i, e in enumerate(elems):
        arr[0, i] = e
    info_json = description_fields(rec.layout, info, ascii=True)[KEY_INFO]
    scipy.io.savemat(path, {path.stem: arr, INFO_VAR: info_json}, do_compression=compress)


def _same(a: Any, b: Any, where: str) -> None:
    """``a`` and ``b`` as loadmat gives them: the same types, shapes, fields and values."""
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
        return
    if not isinstance(a, np.ndarray):
        assert a == b, where
        return
    assert (a.dtype, a.shape) == (b.dtype, b.shape), where
    if a.dtype.names:
        for i, (x, y) in enumerate(zip(a.ravel(), b.ravel(), strict=True)):
            for f in a.dtype.names:
                _same(x[f], y[f], f"{where}[{i}].{f}")
    elif a.dtype.hasobject:
        for i, (x, y) in enumerate(zip(a.ravel(), b.ravel(), strict=True)):
            _same(x, y, f"{where}[{i}]")
    else:
        np.testing.assert_array_equal(a, b, err_msg=where)  # NaN equals NaN here


def _loaded(path: Path) -> dict[str, Any]:
    return {k: v for k, v in scipy.io.loadmat(path).items() if k != "__header__"}


def _same_recording(a: Recording, b: Recording) -> None:
    assert a.layout == b.layout and a.rate_hz == b.rate_hz
    for f in ("positions", "angles", "rms", "extra"):
        np.testing.assert_array_equal(getattr(a.frames, f), getattr(b.frames, f))
    if a.audio is None or b.audio is None:
        assert a.audio is None and b.audio is None
    else:
        np.testing.assert_array_equal(a.audio, b.audio)
        assert a.audio_rate_hz == b.audio_rate_hz
    assert {k: v for k, v in a.metadata.items() if k != "mview_name"} == {
        k: v for k, v in b.metadata.items() if k != "mview_name"
    }
    assert (a.info.text, a.info.words, a.info.phones, a.info.frame, a.info.calibration) == (
        b.info.text, b.info.words, b.info.phones, b.info.frame, b.info.calibration
    )  # fmt: skip


def _recording(audio: bool, seed: int = 3) -> Recording:
    """Three sensors, 60 frames at 250 Hz with NaN dropouts, labels with non-ASCII text."""
    rng = np.random.default_rng(seed)
    data = rng.normal(0, 1, (60, 3, 7)).astype(np.float32)
    data[:, :, :3] = data[:, :, :3] * 5 + np.float32(20)
    data[:, :, 3:5] *= 90
    data[[4, 17, 18], 1, :3] = np.nan
    data[33, :, :3] = np.nan
    layout = SensorLayout("t", (Channel("TT"), Channel("TB"), Channel("UL")), "test sensors")
    info = RecordingInfo(
        text="Päpä sagt „ja“.",
        words=(Interval(0.0, 0.1, "Päpä"), Interval(0.1, 0.24, "ja")),
        phones=(Interval(0.0, 0.05, "p"), Interval(0.05, 0.1, "ɛ")),
    )
    meta: dict[str, Any] = {}
    if audio:
        meta["labels"] = [{"name": "on", "offset_ms": 12.5, "value_ms": None},
                          {"name": "off", "offset_ms": 200.0, "value_ms": 3.0}]  # fmt: skip
    return Recording(
        layout, FrameBlock.from_pos_array(data, rate_hz=250.0), 250.0,
        audio=rng.uniform(-1, 1, (1920, 2)).astype(np.float32) if audio else None,
        audio_rate_hz=8000.0 if audio else None,
        metadata=meta, source="/lab/P01/trial 7.pos", info=info,
    )  # fmt: skip


def _write_both(tmp_path: Path, rec: Recording, source: str) -> tuple[Path, Path, Path]:
    """The streamed file, today's compressed savemat file and the uncompressed one."""
    paths = []
    for sub in ("streamed", "compressed", "plain"):
        (tmp_path / sub).mkdir(exist_ok=True)
        paths.append(tmp_path / sub / "utt_01.mat")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rms and the second audio channel are named lost
        write_mview(paths[0], rec)
    _savemat(paths[1], rec, source, compress=True)
    _savemat(paths[2], rec, source, compress=False)
    return paths[0], paths[1], paths[2]


@pytest.mark.parametrize("audio", [True, False])
def test_streamed_file_is_the_savemat_file(tmp_path: Path, audio: bool) -> None:
    rec = _recording(audio)
    streamed, compressed, plain = _write_both(tmp_path, rec, "trial 7.pos")
    blob = streamed.read_bytes()
    assert blob[HEADER_TEXT:] == plain.read_bytes()[HEADER_TEXT:]
    assert blob[:19] == b"MATLAB 5.0 MAT-file"
    _same(_loaded(streamed), _loaded(compressed), "file")
    _same_recording(read_mview(streamed), read_mview(compressed))
    struct = scipy.io.loadmat(streamed)["utt_01"][0]
    assert [str(e["SOURCE"][0]) for e in struct] == ["trial 7.pos"] * len(struct)
    back = read_mview(streamed)
    np.testing.assert_array_equal(back.frames.positions, rec.frames.positions)  # NaNs kept
    assert back.info.text == rec.info.text and back.info.phones == rec.info.phones


def test_source_is_the_source_files_name_never_empty(tmp_path: Path) -> None:
    """Issue 20 item 4: .mat -> .pos -> .mat wrote SOURCE empty; a Haskins reader failed on it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        write_recording(tmp_path / "t.pos", read_recording(MAT))
        write_recording(tmp_path / "back.mat", read_recording(tmp_path / "t.pos"))
        rec = _recording(audio=False)
        rec.source = None
        write_mview(tmp_path / "made.mat", rec)
        write_mview(tmp_path / "copy.mat", read_recording(MAT))
    for name, want in [("back", "t.pos"), ("made", "made.mat"),
                       ("copy", "S07_sen01_HS01_B01_R01_0004_01")]:  # fmt: skip
        struct = scipy.io.loadmat(tmp_path / f"{name}.mat")[name][0]
        assert [str(e["SOURCE"][0]) for e in struct] == [want] * len(struct), name
    assert read_mview(tmp_path / "back.mat").metadata["mview_source"] == "t.pos"
    assert read_mview(tmp_path / "made.mat").metadata["mview_source"] == "made.mat"


_names = st.lists(st.sampled_from(["TT", "TB", "TD", "UL", "LL", "JAW", "Ch7", "nose_tip"]),
                  min_size=1, max_size=4, unique=True)  # fmt: skip
_text = st.text(st.characters(exclude_categories=("Cs",), exclude_characters="\x00"), max_size=12)


@st.composite
def _recordings(draw: st.DrawFn) -> Recording:
    names = draw(_names)
    n = draw(st.integers(1, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    data = rng.uniform(-100, 100, (n, len(names), 7)).astype(np.float32)
    data[rng.random((n, len(names))) < draw(st.sampled_from([0.0, 0.2])), :3] = np.nan
    rate = draw(st.sampled_from([100.0, 250.0, 1250.5]))
    starts = sorted(draw(st.lists(st.floats(0, 10), max_size=3)))
    words = tuple(Interval(s, s + 0.5, draw(_text)) for s in starts)
    audio = draw(st.none() | st.integers(0, 30).map(lambda m: rng.normal(0, 0.3, (m, 1))))
    return Recording(
        SensorLayout("h", tuple(Channel(x) for x in names), "drawn"),
        FrameBlock.from_pos_array(data, rate_hz=rate), rate,
        audio=None if audio is None else audio.astype(np.float32),
        audio_rate_hz=None if audio is None else 16000.0,
        source=draw(st.sampled_from([None, "a.pos", "/x/y/Ω.h5"])),
        info=RecordingInfo(text=draw(_text) or None, words=words, phones=words[:1]),
    )  # fmt: skip


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(rec=_recordings())
def test_round_trip(tmp_path: Path, rec: Recording) -> None:
    source = Path(rec.source).name if rec.source else "utt_01.mat"
    streamed, compressed, plain = _write_both(tmp_path, rec, source)
    assert streamed.read_bytes()[HEADER_TEXT:] == plain.read_bytes()[HEADER_TEXT:]
    _same(_loaded(streamed), _loaded(compressed), "file")
    back = read_mview(streamed)
    _same_recording(back, read_mview(compressed))
    for f in ("positions", "angles", "extra"):
        np.testing.assert_array_equal(getattr(back.frames, f), getattr(rec.frames, f))
    assert back.layout.names == rec.layout.names and back.rate_hz == rec.rate_hz
    assert (back.info.text or None, back.info.words) == (rec.info.text, rec.info.words)
    assert back.metadata["mview_source"] == source
