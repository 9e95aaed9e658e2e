"""Trials (NNNN.pos + NNNN.wav) and read_recording/write_recording dispatch."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from emacap.errors import FormatError, UsageError
from emacap.formats import detect_format, read_recording, write_recording
from emacap.formats.pos import read_pos, write_pos
from emacap.formats.trial import list_trials, read_trial
from emacap.formats.wav import write_wav
from emacap.model import SensorLayout

DATA = Path(__file__).parent / "data"


def _session(folder: Path, n_trials: int, split: bool = False) -> np.ndarray:
    rng = np.random.default_rng(4)
    audio = rng.uniform(-0.5, 0.5, (4800, 2)).astype(np.float32)
    pos_dir, wav_dir = (folder / "pos", folder / "wav") if split else (folder, folder)
    pos_dir.mkdir(parents=True, exist_ok=True)
    wav_dir.mkdir(parents=True, exist_ok=True)
    for i in (10, 2, 1)[:n_trials]:
        write_pos(pos_dir / f"{i:04d}.pos", rng.normal(size=(25, 16, 7)).astype(np.float32), 250)
        if i != 2:  # trial 2 has no audio
            write_wav(wav_dir / f"{i:04d}.wav", audio, 48000, subtype="FLOAT")
    return audio


@pytest.mark.parametrize("split", [False, True])
def test_trials_pair_pos_with_wav(tmp_path: Path, split: bool) -> None:
    audio = _session(tmp_path, 3, split)
    trials = list_trials(tmp_path)
    assert [t.name for t in trials] == ["0001.pos", "0002.pos", "0010.pos"]
    rec = read_trial(trials[0])
    assert rec.audio is not None and rec.audio.dtype == np.float32
    np.testing.assert_array_equal(rec.audio, audio)
    assert rec.audio_rate_hz == 48000.0 and rec.rate_hz == 250.0 and len(rec.frames) == 25
    assert rec.metadata["trial"] == "0001"
    assert read_trial(trials[1]).audio is None
    assert read_trial(trials[2].with_suffix("")).audio is not None  # stem works too


def test_session_layout_file_is_used(tmp_path: Path, medina_layout: SensorLayout) -> None:
    _session(tmp_path, 1)
    medina_layout.save(tmp_path / "layout.toml")
    assert read_trial(tmp_path / "0010.pos").layout == medina_layout
    assert (
        read_trial(tmp_path / "0010.pos", layout=SensorLayout.generic(16)).layout.name == "generic"
    )



def test_session_layout_that_does_not_fit_is_named_not_blamed_on_option(
    tmp_path: Path, medina_layout: SensorLayout
) -> None:
    medina_layout.save(tmp_path / "layout.toml")
    write_pos(tmp_path / "0001.pos", np.zeros((5, 13, 7), np.float32), 250)
    with pytest.warns(UserWarning, match="session layout 'medina2022' has 16 channels"):
        rec = read_trial(tmp_path / "0001.pos")
    assert rec.layout.names[:2] == ["Ch1", "Ch2"]
    with pytest.raises(UsageError, match=r"^layout: 'medina2022' has 16 channels, .*0001\.pos has 13"):
        read_trial(tmp_path / "0001.pos", layout=medina_layout)  # the parameter, not an option


def test_list_trials_needs_a_folder(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="not a session folder"):
        list_trials(tmp_path / "nope")


def test_detect_and_read_recording_dispatch(tmp_path: Path) -> None:
    assert detect_format(DATA / "ag50x" / "artk_ag501.pos") == "pos"
    assert detect_format(DATA / "ag50x" / "artk_ag500.pos") == "pos"  # by suffix: no magic
    assert detect_format(DATA / "mview" / "F01_B01_S01_R01_N.mat") == "mview"
    assert detect_format(DATA / "est" / "artk_esttrack.bin") == "est"
    assert detect_format(tmp_path) == "trials"
    v1 = tmp_path / "renamed.dat"
    shutil.copy(DATA / "ag50x" / "artk_ag500.pos", v1)
    with pytest.raises(FormatError, match="unknown file format"):
        read_recording(v1)
    with pytest.raises(FormatError, match="wrong magic"):
        read_recording(DATA / "ag50x" / "artk_ag501.txt")  # a table, not an EST track
    with pytest.raises(FormatError, match="session folder"):
        read_recording(tmp_path)
    assert read_recording(DATA / "est" / "artk_esttrack.txt").rate_hz == 200.0
    wave = read_recording(DATA / "ndi_wave" / "Example3.tsv")  # by suffix: plain text
    assert wave.rate_hz == 100.0 and len(wave.frames) == 101  # 100 rows and the lost MeasId 106
    rec = read_recording(DATA / "ag50x" / "artk_ag501.pos", layout="medina2022")
    assert rec.layout.name == "medina2022"


def test_write_recording_pos_keeps_header_and_writes_wav(tmp_path: Path) -> None:
    extra = {"Subject": "F01", "Operator": "kb"}
    write_pos(
        tmp_path / "a.pos", np.ones((4, 3, 7), np.float32), 250, version="V003", extra_fields=extra
    )
    rec = read_recording(tmp_path / "a.pos")
    rec.audio, rec.audio_rate_hz = np.zeros((100, 1), np.float32), 16000.0
    out = write_recording(tmp_path / "b.pos", rec)
    assert out == [tmp_path / "b.pos", tmp_path / "b.wav"]
    h = read_pos(tmp_path / "b.pos").header
    assert h.version == "V003" and h.fields["Subject"] == "F01"
    assert read_recording(tmp_path / "b.pos").audio_rate_hz == 16000.0
    with pytest.raises(UsageError, match="^path: "):
        write_recording(tmp_path / "b.xyz", rec)
    with pytest.raises(UsageError, match="^version: "):
        write_recording(tmp_path / "b.mat", rec, version="V002")
