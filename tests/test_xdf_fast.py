"""emacap's vectorized XDF sample parsing gives what pyxdf's own per-sample loop gives, to
the bit: on the real example files, on any mix of written and deduced stamps in any
numeric format, and on a file cut inside a chunk; and a MoCap stream without channel
meta-data reads as sensors x 7 channels in .pos order."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import pyxdf
from hypothesis import given, settings
from hypothesis import strategies as st
from xdf_writer import BOUNDARY, XdfWriter, chunks

from emacap.formats.xdf import read_xdf, read_xdf_streams

DATA = Path(__file__).parent / "data" / "xdf"
_NUMPY = {"float32": np.float32, "double64": np.float64, "int8": np.int8, "int16": np.int16,
          "int32": np.int32, "int64": np.int64}  # fmt: skip


def _same_as_pyxdf(path: Path, **options: bool) -> None:
    theirs, _ = pyxdf.load_xdf(str(path), **options)
    ours = read_xdf_streams(path, **options)
    assert len(ours) == len(theirs)
    for s in theirs:
        mine = next(o for o in ours if o.stream_id == int(s["info"]["stream_id"]))
        assert mine.time_stamps.tobytes() == np.asarray(s["time_stamps"], np.float64).tobytes()
        if isinstance(s["time_series"], np.ndarray):
            assert mine.time_series.dtype == s["time_series"].dtype
            assert mine.time_series.tobytes() == s["time_series"].tobytes()
        else:
            assert mine.time_series == s["time_series"]


@pytest.mark.parametrize("name", ["minimal", "clock_resets", "empty_streams"])
@pytest.mark.parametrize("dejitter", [True, False])
def test_the_real_files_read_as_pyxdf_reads_them(name: str, dejitter: bool) -> None:
    _same_as_pyxdf(DATA / f"{name}.xdf", dejitter_timestamps=dejitter)


@settings(max_examples=40, deadline=None)
@given(fmt=st.sampled_from(sorted(_NUMPY)), channels=st.integers(1, 5), rate=st.sampled_from([0.0, 100.0, 250.0]),
       chunk_sizes=st.lists(st.integers(0, 300), min_size=1, max_size=4),
       stamp_every=st.integers(1, 400), seed=st.integers(0, 2**32 - 1))  # fmt: skip
def test_any_mix_of_written_and_deduced_stamps(tmp_path_factory, fmt, channels, rate, chunk_sizes,
                                               stamp_every, seed) -> None:  # fmt: skip
    rng = np.random.default_rng(seed)
    path = tmp_path_factory.mktemp("xdf") / "mix.xdf"
    t = 50.0 + rng.random()
    with XdfWriter(path) as w:
        w.add_stream(1, "numbers", "EEG", channels, rate, fmt)
        w.add_stream(2, "labels", "Markers", 1, 0.0, "string")
        for size in chunk_sizes:
            info = np.iinfo(_NUMPY[fmt]) if fmt.startswith("int") else None
            values = (rng.integers(info.min, info.max, (size, channels), endpoint=True)
                      if info is not None else rng.normal(0, 1e3, (size, channels)))  # fmt: skip
            written = rng.random(size) < 1.0 / stamp_every
            if size:
                written[0] = rng.random() < 0.5
            stamps = [t + i / (rate or 10.0) + rng.normal(0, 1e-4) if on else None
                      for i, on in enumerate(written)]  # fmt: skip
            w.samples(1, values, stamps)
            w.samples(2, [["x"]], [t])
            w.clock_offset(1, t, 1e-3 * rng.random())
            w.boundary()
            t += size / (rate or 10.0) + 0.5
    _same_as_pyxdf(path, dejitter_timestamps=False)
    if rate:
        _same_as_pyxdf(path)


def test_a_file_cut_inside_a_chunk_reads_as_pyxdf_recovers_it(tmp_path: Path) -> None:
    path = tmp_path / "cut.xdf"
    with XdfWriter(path) as w:
        w.add_stream(1, "numbers", "EEG", 3, 100.0, "float32")
        for c in range(4):
            w.samples(1, np.full((50, 3), c, np.float32), [10.0 + c] + [None] * 49)
            w.boundary()
    assert [tag for tag, _, _ in chunks(path)].count(BOUNDARY) == 4
    whole = read_xdf_streams(path, dejitter_timestamps=False)[0]
    blob = bytearray(path.read_bytes())
    path.write_bytes(bytes(blob[: len(blob) * 5 // 8]))  # cut inside the third chunk
    _same_as_pyxdf(path, dejitter_timestamps=False)
    # a timestamp size that is neither 0 nor 8 (second sample of the second chunk): pyxdf
    # reads it as 8 and the rest of the chunk as garbage; emacap drops that chunk, and
    # pyxdf goes on at the next boundary chunk, as after any corruption it notices
    second = blob.index(np.full(3, 1, np.float32).tobytes()) + 12
    assert blob[second] == 0
    blob[second] = 5
    path.write_bytes(bytes(blob))
    kept = np.r_[0:50, 100:200]
    got = read_xdf_streams(path, dejitter_timestamps=False)[0]
    assert got.time_series.tobytes() == whole.time_series[kept].tobytes()
    assert got.time_stamps.tobytes() == whole.time_stamps[kept].tobytes()


def test_a_mocap_stream_without_channel_metadata_is_sensors_by_seven(tmp_path: Path) -> None:
    path = tmp_path / "bare.xdf"
    pos = np.random.default_rng(1).normal(0, 20, (40, 2, 7)).astype(np.float32)
    with XdfWriter(path) as w:
        w.add_stream(1, "EMA", "MoCap", 14, 250.0, "float32")
        w.samples(1, pos.reshape(40, 14), [5.0 + i / 250.0 for i in range(40)])
    rec = read_xdf(path)
    assert rec.layout.names == ["Ch1", "Ch2"]
    np.testing.assert_array_equal(rec.frames.to_pos_array(), pos)
