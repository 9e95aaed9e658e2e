"""Praat TextGrids through praatio: write and read back, the trial reader's
same-stem TextGrid, the duration warning, and ``emacap convert`` to a TextGrid."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from praatio import textgrid as ptg

from emacap.cli.main import main
from emacap.errors import FormatError
from emacap.formats import detect_format, read_recording, write_recording
from emacap.formats.pos import write_pos
from emacap.formats.textgrid import (
    MIN_LABEL_S,
    TextGridDurationWarning,
    read_textgrid,
    write_textgrid,
)
from emacap.formats.trial import read_trial
from emacap.formats.wav import write_wav
from emacap.model import FrameBlock
from emacap.recording_info import Interval, MetadataLossWarning, RecordingInfo

MAT = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"

labels = st.text(st.characters(codec="utf-8", exclude_categories=("Cs", "Cc", "Zs", "Zl", "Zp")),
                 min_size=1, max_size=8)  # fmt: skip


@st.composite
def word_tiers(draw: st.DrawFn) -> tuple[float, tuple[Interval, ...]]:
    """Non-overlapping words on [0, duration] with gaps between some of them."""
    cuts = sorted(set(draw(st.lists(st.floats(0.001, 9.999), min_size=2, max_size=12))))
    words = tuple(Interval(a, b, draw(labels)) for a, b in zip(cuts[::2], cuts[1::2], strict=False))
    return 10.0, words


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(tier=word_tiers(), text=labels)
@example(tier=(10.0, (Interval(0.001, 0.0010000000000000002, "0"),)), text="0")  # 2e-19 s long
def test_round_trip_keeps_text_words_and_times(tmp_path: Path, tier: tuple[float, tuple[Interval, ...]],
                                               text: str) -> None:  # fmt: skip
    duration, words = tier
    path = tmp_path / "t.TextGrid"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        write_textgrid(path, RecordingInfo(text=text, words=words), duration)
    # a label shorter than praatio's minimum cannot be written: named in one warning
    kept = tuple(w for w in words if w.end_s - w.start_s >= MIN_LABEL_S)
    lost = [str(c.message) for c in caught if issubclass(c.category, MetadataLossWarning)]
    assert lost == ([] if kept == words else [lost[0]]) and (kept == words or "shorter" in lost[0])
    back = read_textgrid(path)
    assert back.text == text.strip()
    assert back.words == kept  # praatio writes times as repr: exact
    assert (back.start_s, back.end_s) == (0.0, duration)
    assert detect_format(path) == "textgrid"
    # Praat's own reader of the format (praatio) sees the tiers by name
    tg = ptg.openTextgrid(str(path), includeEmptyIntervals=False)
    assert tg.tierNames == (("text", "words") if words else ("text",))


def test_offset_shifts_and_clips_labels(tmp_path: Path) -> None:
    words = (Interval(0.0, 0.2, "a"), Interval(0.3, 0.5, "b"), Interval(0.9, 1.4, "c"))
    path = tmp_path / "t.TextGrid"
    write_textgrid(path, RecordingInfo(words=words), 1.0, offset_s=-0.1)
    got = read_textgrid(path).words
    assert [(w.label, round(w.start_s, 9), round(w.end_s, 9)) for w in got] == [
        ("a", 0.0, 0.1), ("b", 0.2, 0.4), ("c", 0.8, 1.0)]


def test_reads_praat_short_format_and_other_tier_names(tmp_path: Path) -> None:
    tg = ptg.Textgrid(0.0, 2.0)
    tg.addTier(ptg.IntervalTier("Word", [(0.5, 1.0, "hello")], 0.0, 2.0))
    tg.addTier(ptg.IntervalTier("phone", [(0.5, 0.7, "h"), (0.7, 1.0, "@")], 0.0, 2.0))
    tg.addTier(ptg.PointTier("sentence", [(1.0, "not an interval tier")], 0.0, 2.0))
    path = tmp_path / "short.TextGrid"
    tg.save(str(path), format="short_textgrid", includeBlankSpaces=True)
    back = read_textgrid(path)
    assert back.text == ""
    assert back.words == (Interval(0.5, 1.0, "hello"),)
    assert [p.label for p in back.phones] == ["h", "@"]


def test_malformed_textgrid_is_a_format_error_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.TextGrid"
    path.write_text('File type = "ooTextFile"\nObject class = "TextGrid"\n\nxmin = 0\nxmax = oops\n')
    with pytest.raises(FormatError, match="bad.TextGrid"):
        read_textgrid(path)
    with pytest.raises(FormatError, match="labels, not positions"):
        read_recording(path)


def _trial(folder: Path, audio_s: float, rate_hz: float = 250.0) -> Path:
    n = 50
    pos = np.zeros((n, 2, 7), np.float32)
    pos[:, :, 0] = np.arange(n)[:, None]
    write_pos(folder / "0001.pos", pos, rate_hz)
    write_wav(folder / "0001.wav", np.zeros((int(audio_s * 48000), 1), np.float32), 48000)
    return folder / "0001.pos"


def test_trial_picks_up_the_textgrid_beside_its_wav(tmp_path: Path) -> None:
    p = _trial(tmp_path, 0.2)
    words = (Interval(0.02, 0.08, "ba"), Interval(0.1, 0.18, "da"))
    write_textgrid(tmp_path / "0001.TextGrid", RecordingInfo(text="ba da", words=words), 0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rec = read_recording(p)
    assert rec.info.text == "ba da" and rec.info.words == words
    assert rec.info.provenance.sources[0].endswith("0001.pos")
    assert rec.info.provenance.sources[-1].endswith("0001.TextGrid")
    # without the TextGrid: no labels
    (tmp_path / "0001.TextGrid").unlink()
    assert read_recording(p).info.words == ()


@pytest.mark.parametrize(("tg_s", "warns"), [(0.2 + 0.0039, False), (0.2 + 0.0041, True),
                                              (0.2 - 0.0041, True)])  # fmt: skip
def test_duration_differing_by_more_than_one_frame_warns(tmp_path: Path, tg_s: float,
                                                         warns: bool) -> None:  # fmt: skip
    p = _trial(tmp_path, 0.2)  # one frame at 250 Hz: 4 ms
    write_textgrid(tmp_path / "0001.TextGrid", RecordingInfo(text="x"), tg_s)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = read_recording(p)
    hits = [w for w in caught if issubclass(w.category, TextGridDurationWarning)]
    assert len(hits) == (1 if warns else 0)
    if warns:
        assert "0001.TextGrid" in str(hits[0].message) and "4.0 ms" in str(hits[0].message)
    assert rec.info.text == "x"
    with warnings.catch_warnings(record=True) as caught:  # the trial reader of emacap info
        warnings.simplefilter("always")
        read_trial(p, load_audio=False)
    assert sum(issubclass(w.category, TextGridDurationWarning) for w in caught) == (1 if warns else 0)


def test_convert_mview_words_to_textgrid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = read_recording(MAT)
    out = tmp_path / "birch.TextGrid"
    assert main(["convert", str(MAT), str(out)]) == 0
    out_text, err_text = capsys.readouterr()
    assert "labels only (10 words, 29 phones, the prompt)" in out_text
    assert "cannot hold positions, sensor layout, audio" in err_text
    back = read_textgrid(out)
    assert back.text == src.info.text
    assert [w.label for w in back.words] == [w.label for w in src.info.words]
    np.testing.assert_allclose([w.start_s for w in back.words], [w.start_s for w in src.info.words])
    assert src.audio is not None and src.audio_rate_hz
    assert back.end_s == pytest.approx(len(src.audio) / src.audio_rate_hz)
    # and a TextGrid is no input for positions: one line, no traceback
    code = main(["convert", str(out), str(tmp_path / "x.pos")])
    err = capsys.readouterr().err
    assert code != 0 and "labels, not positions" in err and len(err.strip().splitlines()) == 1


def test_write_recording_without_audio_spans_the_ema(tmp_path: Path) -> None:
    from emacap.model import Recording, SensorLayout

    block = FrameBlock.from_pos_array(np.zeros((100, 1, 7), np.float32))
    rec = Recording(SensorLayout.generic(1), block, 100.0,
                    info=RecordingInfo(words=(Interval(0.1, 0.5, "w"),)))  # fmt: skip
    with pytest.warns(MetadataLossWarning):
        write_recording(tmp_path / "a.TextGrid", rec)
    back = read_textgrid(tmp_path / "a.TextGrid")
    assert back.end_s == pytest.approx(1.0) and back.words == (Interval(0.1, 0.5, "w"),)


def test_export_textgrid_is_aligned_to_the_corpus_audio(tmp_path: Path) -> None:
    """EMA that starts 113 ms into the audio: the corpus audio starts at frame 6 (120 ms),
    so a word at s seconds from the first EMA sample is at s - 7 ms in the TextGrid."""
    import json

    import soundfile as sf

    import emacap
    from emacap.export import ExportFrameWarning, ExportSettings, export_corpus
    from emacap.simulators import SimConfig, simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=6, clock_offset_s=0.113), 3.0)
    rec = emacap.synchronize(rec).attach_to(rec)
    words = (Interval(0.2, 0.55, "birch"), Interval(0.6, 1.1, "canoe"), Interval(2.8, 2.99, "x"))
    rec.info = rec.info.replace(text="birch canoe", words=words)
    emacap.write_recording(tmp_path / "t.pos", rec)
    out = tmp_path / "c"
    with pytest.warns(ExportFrameWarning):
        export_corpus([tmp_path / "t.pos"], out, workers=1, settings=ExportSettings(
            head_correct=False, train_fraction=1.0, textgrid=True))  # fmt: skip
    entry = json.loads((out / "manifest.jsonl").read_text())
    assert entry["audio_start_s"] == pytest.approx(0.12)
    tg = read_textgrid(out / "textgrid" / f"{entry['id']}.TextGrid")
    assert tg.text == "birch canoe" and tg.start_s == 0.0
    assert tg.end_s == pytest.approx(sf.info(out / "audio" / f"{entry['id']}.wav").duration)
    shift = entry["sync"]["offset_s"] - entry["audio_start_s"]
    assert shift == pytest.approx(-0.007, abs=1e-4)
    assert [w.label for w in tg.words] == ["birch", "canoe", "x"]
    np.testing.assert_allclose([(w.start_s, w.end_s) for w in tg.words[:2]],
                               [(0.2 + shift, 0.55 + shift), (0.6 + shift, 1.1 + shift)],
                               atol=1e-9)  # fmt: skip
    assert tg.words[2].end_s == tg.end_s  # clipped to the corpus audio
    # without --textgrid: no folder; through the CLI: the same file
    out2 = tmp_path / "cli"
    assert main(["export", str(tmp_path / "t.pos"), "--out", str(out2), "--no-headcorrect",
                 "--split", "1", "--textgrid", "--workers", "1"]) == 0  # fmt: skip
    assert (out2 / "textgrid" / f"{entry['id']}.TextGrid").read_bytes() == (
        out / "textgrid" / f"{entry['id']}.TextGrid").read_bytes()
    with pytest.warns(ExportFrameWarning):
        export_corpus([tmp_path / "t.pos"], tmp_path / "plain", workers=1,
                      settings=ExportSettings(head_correct=False, train_fraction=1.0))  # fmt: skip
    assert not (tmp_path / "plain" / "textgrid").exists()


def test_a_textgrid_on_a_synced_trials_wav_is_moved_by_the_sync_offset(tmp_path: Path) -> None:
    """A Praat TextGrid on the ``.wav`` of a trial whose EMA starts 113 ms into it:
    its words count from the first EMA sample once read, go back onto the wav's
    axis when written, and land on the corpus audio's axis in an export."""
    import json

    import emacap
    from emacap.export import ExportFrameWarning, ExportSettings, export_corpus
    from emacap.formats.textgrid import ema_start_in_audio_s
    from emacap.simulators import SimConfig, simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=6, clock_offset_s=0.113), 3.0)
    rec = emacap.synchronize(rec).attach_to(rec)
    emacap.write_recording(tmp_path / "t.pos", rec)
    offset = ema_start_in_audio_s(rec.info, int(rec.frames.seq[0]))
    assert offset == pytest.approx(0.113, abs=1e-3)
    assert rec.audio is not None and rec.audio_rate_hz
    wav_s = len(rec.audio) / rec.audio_rate_hz
    on_wav = (Interval(0.5, 0.8, "birch"), Interval(1.25, 1.5, "canoe"))
    write_textgrid(tmp_path / "t.TextGrid", RecordingInfo(text="birch canoe", words=on_wav), wav_s)
    got = read_recording(tmp_path / "t.pos")
    np.testing.assert_allclose([(w.start_s, w.end_s) for w in got.info.words],
                               [(0.5 - offset, 0.8 - offset), (1.25 - offset, 1.5 - offset)],
                               rtol=0, atol=1e-12)  # fmt: skip
    # written back (emacap convert trial.pos x.TextGrid): on the wav's axis again
    with pytest.warns(MetadataLossWarning):
        write_recording(tmp_path / "back.TextGrid", got)
    back = read_textgrid(tmp_path / "back.TextGrid")
    np.testing.assert_allclose([(w.start_s, w.end_s) for w in back.words],
                               [(w.start_s, w.end_s) for w in on_wav], rtol=0, atol=1e-12)  # fmt: skip
    # exported: each word where it is in the corpus audio, which starts audio_start_s into the wav
    out = tmp_path / "c"
    with pytest.warns(ExportFrameWarning):
        export_corpus([tmp_path / "t.pos"], out, workers=1, settings=ExportSettings(
            head_correct=False, train_fraction=1.0, textgrid=True))  # fmt: skip
    entry = json.loads((out / "manifest.jsonl").read_text())
    corpus_tg = read_textgrid(out / "textgrid" / f"{entry['id']}.TextGrid")
    start = entry["audio_start_s"]
    np.testing.assert_allclose([(w.start_s, w.end_s) for w in corpus_tg.words],
                               [(w.start_s - start, w.end_s - start) for w in on_wav],
                               rtol=0, atol=1e-6)  # fmt: skip


def test_info_shows_a_textgrid(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    write_textgrid(tmp_path / "a.TextGrid", RecordingInfo(text="ba da", words=(
        Interval(0.1, 0.2, "ba"), Interval(0.3, 0.4, "da"))), 0.5)  # fmt: skip
    assert main(["info", str(tmp_path / "a.TextGrid")]) == 0
    out = capsys.readouterr().out
    assert "format    textgrid" in out and "text=ba da" in out and "words=ba da" in out
