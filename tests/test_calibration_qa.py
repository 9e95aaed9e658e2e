"""Per-trial sensor QA."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from synthetic import synth

from emacap.calibration import (
    QaSettings,
    SessionCalibration,
    calibrate_session,
    occlusal_frame,
    qa_report,
)
from emacap.calibration.qa import best_step
from emacap.errors import UsageError
from emacap.formats.sidecar import to_jsonable
from emacap.model import Recording, SensorLayout

TD, TB, BR, BL, TT, UL, LC, LL = range(8)
UI, LMA, RMA = 10, 11, 12


def _trial(seconds: float = 4.0, **kw) -> tuple[Recording, object]:
    s = synth(seconds, head_deg=20, head_mm=20, noise_mm=0.1, **kw)
    rec = dataclasses.replace(s.recording, frames=s.recording.frames.copy())
    return rec, s


def _levels(report) -> dict[str, str]:
    return {m: lvl for lvl, m in report.issues}


def test_clean_trial_passes() -> None:
    rec, _ = _trial()
    rep = qa_report(rec)
    assert rep.status == "ok", rep.to_text()
    assert [c.status for c in rep.anatomy] == ["ok"] * 4
    assert len(rep.rigidity) == 3 and not any(p.flagged for p in rep.rigidity)
    assert rep.head_valid_pct == 100.0 and rep.loose_sensor is None
    assert {s.name for s in rep.sensors} == set("TD TB BR BL TT UL LC LL LI LJ UI LMA RMA".split())


def test_loose_reference_is_flagged_and_located() -> None:
    rec, s = _trial(6.0)
    # LMA slips 1.5 mm backwards and 1.5 mm outwards at 3.2 s. (A slip at right
    # angles to the references' plane would change their distances only to second order:
    # three sensors cannot see it.)
    shift = np.array([-1.5, 1.5, 0.0])
    at = int(3.2 * 250)
    rec.frames.positions[at:, LMA] += (s.rotation[at:] @ shift).astype(np.float32)
    rep = qa_report(rec)
    assert rep.status == "fail"
    flagged = {(p.a, p.b) for p in rep.rigidity if p.flagged}
    assert flagged == {("UI", "LMA"), ("LMA", "RMA")}
    assert rep.loose_sensor == "LMA"
    assert rep.loose_at_s == pytest.approx(3.2, abs=0.02)
    assert any("LMA came loose at 3.20 s" in m for m in _levels(rep))


@pytest.mark.parametrize(
    "a, b, rule",
    [(TT, TD, "TT anterior of TB"), (UL, LL, "UL above LL"), (BL, BR, "BL left of BR")],
)
def test_swapped_sensors_fail_the_anatomy_check(a: int, b: int, rule: str) -> None:
    rec, _ = _trial()
    p = rec.frames.positions
    p[:, [a, b]] = p[:, [b, a]]
    rep = qa_report(rec)
    check = next(c for c in rep.anatomy if c.rule == rule)
    assert check.status == "fail" and check.fraction < 0.1
    assert any(rule in m and "swapped" in m for m in _levels(rep))


def test_dropout_rms_and_spikes_are_reported() -> None:
    rec, _ = _trial()
    f = rec.frames
    f.positions[100:300, TB] = np.nan  # 20% dropout
    f.rms[:, UL] = 40.0
    f.positions[500, LL] += np.float32(10.0)  # one-frame glitch: out and back
    rep = qa_report(rec)
    by = {s.name: s for s in rep.sensors}
    assert by["TB"].dropout_pct == pytest.approx(20.0)
    assert by["UL"].rms_over_pct == 100.0 and by["UL"].rms_median == 40.0
    assert by["LL"].spikes == 2 and by["LL"].spike_times_s[0] == pytest.approx(2.0)
    msgs = _levels(rep)
    assert msgs["TB (Ch2) missing in 20.0% of frames"] == "warn"
    assert any(m.startswith("UL (Ch6) rms above 25") for m in msgs)
    assert any(m.startswith("LL (Ch8) 2 velocity spikes") for m in msgs)
    assert rep.status == "warn"


def test_settings_change_the_verdict() -> None:
    rec, _ = _trial()
    rec.frames.rms[:, UL] = 40.0
    assert qa_report(rec, settings=QaSettings(rms_threshold=50.0)).status == "ok"


def test_report_as_json_and_text() -> None:
    rec, _ = _trial()
    rec.frames.positions[:, UI] = np.nan
    rep = qa_report(rec)
    d = json.loads(json.dumps(to_jsonable(rep.to_dict())))
    assert d["status"] == "fail" and d["head_valid_pct"] == 0.0
    assert d["settings"]["rigidity_max_std_mm"] == 0.5
    assert {"level": "fail", "message": "UI (Ch11) missing in 100.0% of frames"} in d["issues"]
    text = rep.to_text()
    assert text.splitlines()[0].startswith("QA synthetic: FAIL")
    assert "LMA-RMA" in text and "UI (Ch11) missing" in text


def test_occlusal_recording_is_checked_in_its_own_frame() -> None:
    rec, s = _trial()
    rec.frames.positions[:] = s.head.astype(np.float32)  # already anatomical axes
    rec.frames.positions[:, [UI, LMA, RMA]] = np.nan
    rep = qa_report(dataclasses.replace(rec, info=rec.info.replace(frame="occlusal")))
    assert rep.anatomy_frame == "occlusal" and len(rep.anatomy) == 4
    assert all(c.status == "ok" for c in rep.anatomy)


def test_generic_layout_skips_anatomy_and_checks_channel_counts() -> None:
    rec, _ = _trial(1.0)
    generic = dataclasses.replace(rec, layout=SensorLayout.generic(16))
    rep = qa_report(generic, ref_channels=[UI, LMA, RMA])
    assert rep.anatomy == [] and rep.anatomy_frame.startswith("none")
    assert len(rep.rigidity) == 3
    with pytest.raises(UsageError, match="layout .generic. has 12 channels, the frames have 16"):
        qa_report(dataclasses.replace(rec, layout=SensorLayout.generic(12)))
    with pytest.raises(UsageError, match="^ref_channels: channel 20"):
        qa_report(rec, ref_channels=[10, 11, 19])
    with pytest.raises(UsageError, match="^ref_channels: channels repeat"):
        qa_report(rec, ref_channels=[10, 11, 10])
    with pytest.raises(UsageError, match="^ref_channels: 2 reference channels given"):
        qa_report(rec, ref_channels=[10, 11])


def test_empty_trial_fails() -> None:
    rec, _ = _trial(0.2)
    rep = qa_report(dataclasses.replace(rec, frames=rec.frames[:0]))
    assert rep.status == "fail" and ("fail", "the trial has no frames") in rep.issues


@pytest.mark.filterwarnings("error")  # no numpy warnings from the degenerate head frame
@pytest.mark.parametrize("collapse", ["coincident", "collinear"])
def test_degenerate_references_fail_without_warnings(collapse: str) -> None:
    rec, _ = _trial(1.0)
    p = rec.frames.positions
    p[:, RMA] = p[:, UI] if collapse == "coincident" else 0.5 * (p[:, UI] + p[:, LMA])
    rep = qa_report(rec)
    want = "sensors UI and RMA coincide" if collapse == "coincident" else "sensors are collinear"
    geometry = [m for lvl, m in rep.issues if lvl == "fail" and m.startswith("references: ")]
    assert len(geometry) == 1 and want in geometry[0], rep.issues
    assert geometry[0].endswith("head correction is impossible")
    assert rep.status == "fail" and rep.head_valid_pct == 0.0


def test_best_step_finds_the_step() -> None:
    rng = np.random.default_rng(0)
    v = np.r_[np.zeros(300), np.full(200, 1.5)] + rng.normal(0, 0.2, 500)
    i, step = best_step(v)
    assert abs(i - 300) <= 3 and step == pytest.approx(1.5, abs=0.1)


def test_real_haskins_speech_passes(data_dir) -> None:
    # Real articulation (Haskins IEEE corpus, already head-corrected, x anterior, z up):
    # its speeds stay below the spike threshold and its sensors are in anatomical order.
    from emacap.formats import read_mview

    rec = read_mview(data_dir / "mview" / "F01_B01_S01_R01_N.mat")
    # its axes are anatomical: check them as they are
    rec = dataclasses.replace(rec, info=rec.info.replace(frame="occlusal"))
    rep = qa_report(rec)
    assert rep.status == "ok", rep.to_text()
    assert {c.rule: c.status for c in rep.anatomy} == {
        "TT anterior of TB": "ok",
        "TB anterior of TD": "ok",  # Haskins TR is the tongue dorsum, by its alias
        "UL above LL": "ok",
    }
    assert 100 < max(s.max_speed_mm_s for s in rep.sensors) < QaSettings().max_speed_mm_s
    assert rep.head_valid_pct is None and "no reference sensors" in rep.to_text()
    tt, tb = rec.layout.index("TT"), rec.layout.index("TB")
    p = rec.frames.positions.copy()
    p[:, [tt, tb]] = p[:, [tb, tt]]
    swapped = dataclasses.replace(rec, frames=dataclasses.replace(rec.frames, positions=p))
    assert qa_report(swapped).status == "fail"


def test_simulated_loose_reference_is_located() -> None:
    from emacap.simulators.config import FaultConfig, LooseSensor, SimConfig
    from emacap.simulators.engine import simulate_trial

    faults = FaultConfig(loose_sensor=LooseSensor("LMA", at_s=3.0, shift_mm=2.0))
    rec, truth = simulate_trial(SimConfig(seed=4, faults=faults), 6.0)
    rep = qa_report(rec)
    assert rep.loose_sensor == "LMA", rep.to_text()
    assert 3.0 <= rep.loose_at_s <= 3.25  # the simulated slide takes 0.2 s
    clean = qa_report(simulate_trial(SimConfig(seed=4), 6.0)[0])
    assert clean.loose_sensor is None and not any(p.flagged for p in clean.rigidity)


@pytest.mark.parametrize("rate", [250.0, 1250.0])
def test_spikes_judged_in_time_not_frames(rate: float) -> None:
    """Noise at 1250 Hz is no spike; a 5 mm one-frame glitch is one at any rate."""
    from emacap.simulators.config import SimConfig
    from emacap.simulators.engine import simulate_trial

    rec, _ = simulate_trial(SimConfig(seed=2, rate_hz=rate), 3.0)
    assert all(s.spikes == 0 for s in qa_report(rec).sensors)
    frames = rec.frames.copy()
    frames.positions[int(1.5 * rate), LL] += np.float32(5.0)
    glitched = qa_report(dataclasses.replace(rec, frames=frames))
    by = {s.name: s for s in glitched.sensors}
    assert by["LL"].spikes >= 1
    assert by["LL"].spike_times_s[0] == pytest.approx(1.5, abs=0.01)


def _mirrored(calib: SessionCalibration) -> SessionCalibration:
    """The calibration a biteplate with its left and right sensors swapped gives
    (what ``headcorrect --bp 14,16,15`` wrote before the order check)."""
    occ = calib.occlusal
    assert occ is not None
    to_ref = occ.transform.inverse()
    p = {k: to_ref.apply(v) for k, v in occ.points.items()}
    flipped = occlusal_frame(p["front"], p["right"], p["left"], ui=p["ui"])
    return SessionCalibration(calib.reference_pose, calib.references, flipped)


def test_upside_down_occlusal_data_fails_in_its_own_frame() -> None:
    from emacap.simulators.config import SimConfig
    from emacap.simulators.engine import simulate_trial

    bite, _ = simulate_trial(SimConfig(seed=7, biteplate=True), 4.0)
    trial, _ = simulate_trial(SimConfig(seed=8, biteplate=True), 4.0)
    refs = bite.layout.references
    calib = calibrate_session(bite, refs, biteplate=bite, bp_channels=[13, 14, 15])
    good = qa_report(calib.correct(trial))
    assert good.status == "ok" and good.anatomy_frame == "occlusal", good.to_text()
    assert {c.rule for c in good.anatomy} >= {"UL above LL", "LMA left of RMA", "UI anterior of LMA"}
    bad = qa_report(_mirrored(calib).correct(trial))
    status = {c.rule: c.status for c in bad.anatomy}
    assert bad.status == "fail" and bad.anatomy_frame == "occlusal"
    assert status["UL above LL"] == status["LMA left of RMA"] == status["BL left of BR"] == "fail"
    assert status["TT anterior of TB"] == status["UI anterior of RMA"] == "ok"  # x is kept


def test_rebuilt_frame_does_not_check_its_own_references() -> None:
    rec, _ = _trial(1.0)
    rep = qa_report(rec)  # device frame: the frame is built from UI, LMA and RMA
    assert rep.anatomy_frame.startswith("reference (UI/LMA/RMA")
    assert not any("MA" in c.rule for c in rep.anatomy)
