"""``emacap sync check`` on real .pos/.wav files written by emacap.formats."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from synthetic import AUDIO_RATE, RATE, delay_pulses, make_trial

from emacap.cli.main import main
from emacap.formats import write_pos, write_wav


@pytest.fixture
def trial_files(tmp_path):
    def write(name="t", **kw):
        tr = make_trial(12.0, **kw)
        pos, wav = tmp_path / f"{name}.pos", tmp_path / f"{name}.wav"
        write_pos(pos, tr.frames, RATE)
        write_wav(wav, tr.audio, AUDIO_RATE, subtype="PCM_24")
        return tr, str(pos), str(wav)

    return write


def test_check_prints_the_model(trial_files, capsys):
    _tr, pos, wav = trial_files(offset_s=0.31, drift_ppm=-120.0, polarity=-1)
    assert main(["sync", "check", "--pos", pos, "--wav", wav]) == 0
    out = capsys.readouterr().out
    assert "sync by pulses" in out
    assert "0.31000" in out and "-120.0" in out
    assert "12 expected, 13 found, 12 used, 0 rejected, 1 outside the EMA span" in out
    assert "flags           sync: pulses" in out


def test_check_json_matches_ground_truth(trial_files, capsys):
    tr, pos, wav = trial_files(offset_s=0.05, drift_ppm=150.0, noise=0.02)
    assert main(["sync", "check", "--pos", pos, "--wav", wav, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    from emacap.sync import ClockModel

    m = ClockModel.from_dict(d["model"])
    err = m.position(tr.frames.seq) - tr.truth
    assert np.abs(err).max() < 0.5  # samples, through a 24-bit WAV
    assert d["quality"]["method"] == "pulses" and d["quality"]["flags"] == ["sync: pulses"]
    assert abs(d["quality"]["drift_ppm"] - 150.0) < 0.5


def test_start_offset_resolves_a_late_start(trial_files, capsys):
    # audio starts 2.6 s before the EMA: the start-together guess is 2.6 pulses off
    tr, pos, wav = trial_files(offset_s=2.6)
    assert (
        main(["sync", "check", "--pos", pos, "--wav", wav, "--start-offset", "2.5", "--json"]) == 0
    )
    d = json.loads(capsys.readouterr().out)
    assert abs(d["quality"]["offset_s"] - 2.6) < 1e-5
    assert not any("--start-offset" in n for n in d["quality"]["notes"])
    # without it the edges lie 0.4 periods off every pulse frame: the error names the option
    assert main(["sync", "check", "--pos", pos, "--wav", wav]) == 1
    err = capsys.readouterr().err
    assert "or give --start-offset" in err
    # the library's parameters, as the options that set them (the channel from 1)
    assert "is --sync-channel 2 the sync channel, is --pulse-period 250 right" in err
    assert "sync_channel" not in err and "coarse" not in err and "pulse_period" not in err


def test_the_start_together_assumption_is_stated(trial_files, capsys):
    # audio 1.2 s before the EMA: the pulses are taken one period off, and nothing in
    # a .pos/.wav pair can tell; the note says what the match assumed
    _tr, pos, wav = trial_files(offset_s=1.2)
    assert main(["sync", "check", "--pos", pos, "--wav", wav]) == 0
    out = capsys.readouterr().out
    assert "offset          0.200000 s" in out
    assert "within 0.5 s of frame 0 (no host time); if the audio started earlier" in out


def test_strict_fails_on_flags(trial_files, capsys):
    _tr, pos, wav = trial_files(drop_pulses=(3,))
    assert main(["sync", "check", "--pos", pos, "--wav", wav]) == 0
    assert main(["sync", "check", "--pos", pos, "--wav", wav, "--strict"]) == 1
    assert "missing-pulses" in capsys.readouterr().out


def test_wrong_sync_channel_is_a_one_line_usage_error(trial_files, capsys):
    _tr, pos, wav = trial_files()
    assert main(["sync", "check", "--pos", pos, "--wav", wav, "--sync-channel", "5"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("emacap sync: error: --sync-channel 5:")
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_silent_channel_is_a_one_line_error(trial_files, capsys):
    _tr, pos, wav = trial_files(amplitude=0.0)
    assert main(["sync", "check", "--pos", pos, "--wav", wav]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"emacap sync: error: {pos} + {wav}: ")
    assert "sync channel is silent" in err and len(err.strip().splitlines()) == 1


def test_speech_channel_is_not_mistaken_for_pulses(trial_files, capsys):
    _tr, pos, wav = trial_files()
    # the first channel holds silence here; it must not produce a model
    assert main(["sync", "check", "--pos", pos, "--wav", wav, "--sync-channel", "1"]) == 1
    err = capsys.readouterr().err
    assert "--sync-channel 1: sync channel is silent" in err and "sync_channel" not in err


def test_sync_channel_is_numbered_from_one(trial_files, capsys):
    _tr, pos, wav = trial_files()
    files = ["sync", "check", "--pos", pos, "--wav", wav, "--json"]
    assert main(files) == 0
    default = json.loads(capsys.readouterr().out)
    assert main([*files, "--sync-channel", "2"]) == 0
    assert json.loads(capsys.readouterr().out) == default
    assert default["quality"]["method"] == "pulses"
    assert main([*files, "--sync-channel", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("emacap sync: error: --sync-channel 0: the audio has 2 channel(s)")
    assert "1..2" in err and len(err.strip().splitlines()) == 1


def test_sync_without_action_prints_help(capsys):
    assert main(["sync"]) == 2
    assert "check" in capsys.readouterr().out


@pytest.fixture(scope="module")
def simulated_session(tmp_path_factory):
    """The operator's check: a trial from ``emacap simulate`` with 80 ppm drift."""
    out = tmp_path_factory.mktemp("sim") / "s"
    args = ["simulate", "--out", str(out), "--trials", "1", "--seconds", "20"]
    assert main([*args, "--drift-ppm", "80"]) == 0
    return out


def test_check_a_simulated_session_in_text_and_json(simulated_session, capsys):
    from emacap.simulators import GroundTruth
    from emacap.sync import ClockModel

    capsys.readouterr()
    pos, wav = simulated_session / "trials" / "0001.pos", simulated_session / "trials" / "0001.wav"
    files = ["--pos", str(pos), "--wav", str(wav)]
    assert main(["sync", "check", *files]) == 0
    text = capsys.readouterr().out
    drift = float(text.split("drift", 1)[1].split()[0])
    assert drift == pytest.approx(80.0, abs=0.5)
    # frame 0's pulse rises on the first audio sample: not measurable, not expected
    assert "19 expected, 19 found, 19 used, 0 rejected" in text
    assert "flags           sync: pulses\n" in text

    assert main(["sync", "check", *files, "--json", "--strict"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["quality"]["drift_ppm"] == pytest.approx(80.0, abs=0.5)
    assert d["quality"]["flags"] == ["sync: pulses"]
    truth = GroundTruth.load(simulated_session / "trials" / "0001.truth.npz")
    err = ClockModel.from_dict(d["model"]).position(truth.seq) - truth.audio_position
    assert np.sqrt(np.mean(err**2)) <= 0.1 and np.abs(err).max() <= 0.5


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_non_finite_start_offset_is_a_one_line_usage_error(trial_files, capsys, value):
    _tr, pos, wav = trial_files()
    assert main(["sync", "check", "--pos", pos, "--wav", wav, "--start-offset", value]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"emacap sync: error: --start-offset {value}:")
    assert len(err.strip().splitlines()) == 1


def test_clipped_channel_in_a_file_is_a_one_line_error(trial_files, capsys):
    # the sync input's gain far too high: the channel rests on the rail
    _tr, pos, wav = trial_files(amplitude=-0.8, dc=1.5)
    assert main(["sync", "check", "--pos", pos, "--wav", wav]) == 1
    err = capsys.readouterr().err
    assert "sync channel is clipped" in err and "no host time" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_check_names_outlying_edges_and_lists_pulses_in_json(tmp_path, capsys):
    tr = make_trial(12.0)
    delay_pulses(tr, {1000: 20})  # 0.42 ms late
    pos, wav = tmp_path / "o.pos", tmp_path / "o.wav"
    write_pos(pos, tr.frames, RATE)
    write_wav(wav, tr.audio, AUDIO_RATE, subtype="PCM_24")
    assert main(["sync", "check", "--pos", str(pos), "--wav", str(wav)]) == 0
    assert "outliers        seq 1000 (+41" in capsys.readouterr().out
    assert main(["sync", "check", "--pos", str(pos), "--wav", str(wav), "--json"]) == 0
    pulses = json.loads(capsys.readouterr().out)["pulses"]
    assert pulses["seq"] == [k * 250 for k in range(12)]
    assert [k for k, u in zip(pulses["seq"], pulses["used"], strict=True) if not u] == [1000]
    assert pulses["residual_us"][4] == pytest.approx(20 / 0.048, rel=0.01)


def test_check_a_simulated_session_with_a_clock_jump(tmp_path, capsys):
    from emacap.simulators import GroundTruth
    from emacap.sync import ClockModel

    out = tmp_path / "jump"
    args = ["simulate", "--out", str(out), "--seconds", "20", "--drift-ppm", "120"]
    assert main([*args, "--clock-jump", "8:30", "--seed", "4"]) == 0
    capsys.readouterr()
    files = ["--pos", str(out / "trials" / "0001.pos"), "--wav", str(out / "trials" / "0001.wav")]
    assert main(["sync", "check", *files, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["quality"]["flags"] == ["sync: pulses", "pulse-step", "expected-error>1ms"]
    truth = GroundTruth.load(out / "trials" / "0001.truth.npz")
    err = ClockModel.from_dict(d["model"]).position(truth.seq) - truth.audio_position
    # the jump is at frame 2000, between the pulses of frames 1750 and 2000
    away = (truth.seq <= 1750) | (truth.seq >= 2000)
    assert np.abs(err[away]).max() < 0.5
    assert np.abs(err[~away]).max() <= 30e-3 * 48000 + 0.5


@given(st.integers(0, 63), st.integers(1, 10_000), st.text(alphabet="abc .;:()", max_size=30))
def test_library_parameters_read_as_options(channel, period, prose):
    from emacap.cli.sync import in_option_terms

    # in words around the names, as in every note (a name glued to a word is not one)
    note = (
        f"{prose} sync_channel={channel}: is pulse_period={period} right? "
        f"or give coarse (an approximate ClockModel){prose}"
    )
    want = (
        f"{prose} --sync-channel {channel + 1}: is --pulse-period {period} right? "
        f"or give --start-offset{prose}"
    )
    assert in_option_terms(note) == want
    assert in_option_terms(prose) == prose
