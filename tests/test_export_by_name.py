"""Calibration is applied by sensor name: a session whose trials order their channels
differently exports trial by trial as if they did not (the real-labs issue)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from emacap.calibration.session import SessionCalibration, calibrate_session
from emacap.cli.main import main
from emacap.cli.simulate import write_session
from emacap.errors import CalibrationError, FormatError
from emacap.formats import read_recording, write_recording
from emacap.model import FrameBlock, Recording, SensorLayout
from emacap.simulators.config import SimConfig

TRIALS = 4


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("by-name") / "session"
    write_session(out, SimConfig(seed=11), TRIALS, 2.0)
    return out


def permuted(rec: Recording, order: list[int]) -> Recording:
    """The same recording with its channels stored in ``order`` (names go with them)."""
    f = rec.frames
    frames = FrameBlock(f.seq, f.device_time_ns, f.host_time_ns, f.positions[:, order],
                        f.angles[:, order], f.rms[:, order], f.flags, f.extra[:, order])  # fmt: skip
    lay = SensorLayout(rec.layout.name, tuple(rec.layout.channels[i] for i in order))
    return replace(rec, frames=frames, layout=lay)


def _swap_in_place(trial: Path, a: str, b: str) -> None:
    rec = read_recording(trial)
    order = list(range(rec.layout.n_channels))
    i, j = rec.layout.index(a), rec.layout.index(b)
    order[i], order[j] = j, i
    write_recording(trial, permuted(rec, order))


def _export(source: Path, out: Path) -> list[dict]:
    assert main(["export", str(source), "--out", str(out), "--json"]) == 0
    lines = (out / "manifest.jsonl").read_text("utf-8").splitlines()
    return [json.loads(x) for x in lines if x.strip()]


def test_swapped_references_export_as_the_unswapped_session(session, tmp_path, capsys):
    plain = _export(session, tmp_path / "plain")
    swapped_session = tmp_path / "swapped" / session.name  # the same ids
    shutil.copytree(session, swapped_session)
    _swap_in_place(swapped_session / "trials" / "0003.pos", "LMA", "RMA")
    # and the references moved to the first channels in another trial
    rec = read_recording(swapped_session / "trials" / "0004.pos")
    refs = rec.layout.references
    order = refs + [i for i in range(rec.layout.n_channels) if i not in refs]
    write_recording(swapped_session / "trials" / "0004.pos", permuted(rec, order))
    for k in ("0003", "0004"):  # the trials really are stored in another order
        assert (read_recording(swapped_session / "trials" / f"{k}.pos").layout.names
                != read_recording(session / "trials" / f"{k}.pos").layout.names)  # fmt: skip
    swapped = _export(swapped_session, tmp_path / "swapped-corpus")
    capsys.readouterr()
    ids = [u["id"] for u in plain]
    assert ids == [u["id"] for u in swapped] and len(ids) == TRIALS
    for uid in ids:
        a = np.load(tmp_path / "plain" / "ema" / f"{uid}.npy")
        b = np.load(tmp_path / "swapped-corpus" / "ema" / f"{uid}.npy")
        assert a.shape == b.shape
        assert np.nanmax(np.abs(a - b)) < 0.1, uid  # mm
        assert np.array_equal(np.isnan(a), np.isnan(b))


def test_a_trial_without_a_reference_sensor_is_refused_naming_it(session):
    ref = read_recording(session / "trials" / "0001.pos")
    cal = calibrate_session(ref, ref.layout.references)
    assert cal.references == ("UI", "LMA", "RMA")
    trial = read_recording(session / "trials" / "0002.pos")
    i = trial.layout.index("LMA")
    renamed = replace(trial, layout=SensorLayout("x", tuple(
        replace(c, name="Ch99") if k == i else c for k, c in enumerate(trial.layout.channels))),
        source="trials/0002.pos")  # fmt: skip
    with pytest.raises(CalibrationError, match=r"^trials/0002.pos: no reference sensor LMA"):
        cal.correct(renamed)
    # the record keeps names, so a reloaded calibration refuses the same way
    back = SessionCalibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back.references == cal.references
    with pytest.raises(CalibrationError, match="no reference sensor LMA"):
        back.correct(renamed)


def test_a_record_with_channel_numbers_only_is_refused():
    with pytest.raises(FormatError, match="names no reference sensors"):
        SessionCalibration.from_dict({"ref_channels": [11, 12, 13], "reference_pose": {}})


def test_an_alias_finds_the_same_reference(session):
    ref = read_recording(session / "trials" / "0001.pos")
    cal = calibrate_session(ref, ref.layout.references)
    trial = read_recording(session / "trials" / "0002.pos")
    aliased = replace(trial, layout=SensorLayout("haskins", tuple(
        replace(c, name={"UI": "REF", "LMA": "LM", "RMA": "RM"}.get(c.name, c.name))
        for c in trial.layout.channels)))  # fmt: skip
    a, b = cal.correct(trial), cal.correct(aliased)
    np.testing.assert_array_equal(a.frames.positions, b.frames.positions)


def test_biteplate_sensors_are_found_by_name_in_any_order():
    from emacap.acquisition.session_calibration import biteplate_channels
    from emacap.sensors import Channel, ChannelRole

    names = ["BPR", "TT", "BPF", "UI", "BPL", "Ch6"]
    roles = [ChannelRole.BITEPLATE, ChannelRole.ARTICULATOR, ChannelRole.BITEPLATE,
             ChannelRole.REFERENCE, ChannelRole.BITEPLATE, ChannelRole.UNUSED]  # fmt: skip
    lay = SensorLayout("bp", tuple(Channel(n, r) for n, r in zip(names, roles, strict=True)))
    pos = np.ones((20, 6, 3), np.float32)
    frames = FrameBlock.from_pos_array(np.concatenate([pos, np.zeros((20, 6, 4), np.float32)], 2))
    rec = Recording(lay, frames, 250.0)
    assert biteplate_channels(rec) == [2, 4, 0]  # front, left, right
