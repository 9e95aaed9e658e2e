"""``emacap headcorrect`` and ``emacap qa`` on real .pos files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from synthetic import HEAD_POINTS, synth
from test_calibration_qa import _mirrored

from emacap.calibration import SessionCalibration
from emacap.cli.main import main
from emacap.formats import read_pos, read_recording, write_pos, write_recording


def _write(path: Path, s, mutate=None) -> Path:
    data = s.recording.frames.to_pos_array()
    if mutate is not None:
        mutate(data)
    write_pos(path, data, 250.0)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("hc")
    rest = synth(4.0, head_deg=0, head_mm=0, seed=1)
    bite = synth(4.0, head_deg=10, head_mm=10, seed=2)
    trial = synth(3.0, head_deg=30, head_mm=30, seed=3)
    return {
        "dir": d,
        "rest": rest,
        "trial": trial,
        "ref": _write(d / "rest.pos", rest),
        "bp": _write(d / "bite.pos", bite),
        "in": _write(d / "trial.pos", trial),
    }


def _headcorrect(files: dict, out: Path, *extra: str) -> int:
    """``emacap headcorrect`` of the moving trial against the rest reference."""
    argv = ["headcorrect", str(files["in"]), "--refs", "11,12,13", "--reference"]
    return main([*argv, str(files["ref"]), *extra, "-o", str(out)])


def _one_line_error(capsys, code: int, argv: list[str], expected: int, match: str) -> str:
    assert code == expected
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"emacap {argv[0]}: error: ") and match in err, err
    return err


def test_headcorrect_into_the_reference_frame(files, capsys) -> None:
    out = files["dir"] / "out_head.pos"
    code = _headcorrect(files, out)
    assert code == 0
    msg = capsys.readouterr().out
    assert "in the head frame; 0 frames not correctable" in msg
    pos = read_pos(out)
    assert pos.header.fields["CoordinateFrame"] == "head"
    assert pos.header.fields["HeadCorrectionRefs"] == "Ch11,Ch12,Ch13"  # by name
    assert pos.header.fields["Lowpass"] == (
        "articulators 20 Hz, references 5 Hz, Butterworth order 4 zero-phase, gaps <= 50 ms filled"
    )
    rest, trial = files["rest"], files["trial"]
    expected = trial.head @ rest.rotation[0].T + rest.translation[0]
    got = np.asarray(pos.data[:, :, :3])
    assert np.abs(got[75:-75, :13] - expected[75:-75, :13]).max() < 0.05
    record = json.loads(out.with_suffix(".calibration.json").read_text())
    assert record["filters"]["articulator_cutoff_hz"] == 20.0 and record["occlusal"] is None


@pytest.mark.parametrize(
    "mode, origin", [("occlusal", [HEAD_POINTS[10][0], 0, 0]), ("normpos", HEAD_POINTS[10])]
)
def test_headcorrect_into_the_occlusal_frame(files, capsys, mode: str, origin) -> None:
    out = files["dir"] / f"out_{mode}.pos"
    bp = ["--biteplate", str(files["bp"]), "--bp", "14,15,16"]
    code = _headcorrect(files, out, *bp, "--mode", mode, "--json")
    assert code == 0
    record = json.loads(capsys.readouterr().out)
    assert record["frame"] == mode and record["occlusal"]["mode"] == mode
    got = np.asarray(read_pos(out).data[:, :13, :3])
    expected = files["trial"].head[:, :13] - np.asarray(origin)
    assert np.abs(got[75:-75] - expected[75:-75]).max() < 0.05  # past the filters' edge transients


def test_headcorrect_unfiltered_is_exact(files, capsys) -> None:
    out = files["dir"] / "raw.pos"
    assert _headcorrect(files, out, "--no-filter") == 0
    capsys.readouterr()
    assert read_pos(out).header.fields["Lowpass"].startswith("articulators none, references none")
    rest, trial = files["rest"], files["trial"]
    expected = trial.head @ rest.rotation[0].T + rest.translation[0]
    assert np.abs(np.asarray(read_pos(out).data[:, :, :3]) - expected).max() < 2e-3


@pytest.mark.parametrize(
    "extra, expected, match",
    [
        (["--refs", "11,12,17"], 2, "--refs: channel 17 out of range 1..16"),
        (["--refs", "11,12"], 2, "--refs: 2 reference channels given, at least 3 needed"),
        (["--refs", "11,x,13"], 2, "--refs: no channel 'x' in layout"),
        (["--refs", "11,12,13", "--biteplate", "BP"], 2, "--biteplate and --bp go together"),
        (["--refs", "11,12,13", "--bp", "14,15,16"], 2, "--biteplate and --bp go together"),
        (
            ["--refs", "11,12,13", "--biteplate", "BP", "--bp", "14,15,99"],
            2,
            "--bp: channel 99 out of range 1..16",
        ),
        (["--refs", "11,12,13", "--ref-duration", "-1"], 2, "--ref-duration: must be positive"),
        (["--refs", "11,12,13", "--ref-start", "-2"], 2, "--ref-start: must be >= 0 s"),
        (
            ["--refs", "11,12,13", "--ref-start", "99"],
            2,
            "--ref-start: 99.0 s is outside the reference recording (0..4.000 s)",
        ),
        (
            ["--refs", "11,12,13", "--art-cutoff", "200"],
            2,
            "--art-cutoff: 200 Hz must lie between 0 and the Nyquist frequency 125 Hz",
        ),
        (["--refs", "11,12,13", "--ref-cutoff", "0"], 2, "--ref-cutoff: 0 Hz must lie between"),
    ],
)
def test_headcorrect_bad_options(files, capsys, extra, expected: int, match: str) -> None:
    extra = [str(files["bp"]) if a == "BP" else a for a in extra]
    argv = [
        "headcorrect",
        str(files["in"]),
        "--reference",
        str(files["ref"]),
        *extra,
        "-o",
        str(files["dir"] / "bad.pos"),
    ]
    _one_line_error(capsys, main(argv), argv, expected, match)


def test_headcorrect_bad_reference_and_biteplate_files(files, capsys) -> None:
    d = files["dir"]

    def collinear(data: np.ndarray) -> None:
        data[:, 11, :3] = 0.5 * (data[:, 10, :3] + data[:, 12, :3])

    def coincident(data: np.ndarray) -> None:
        data[:, 12, :3] = data[:, 10, :3]

    def untracked(c: int):
        def f(data: np.ndarray) -> None:
            data[:, c, :3] = np.nan

        return f

    cases = [
        (["--reference", str(_write(d / "col.pos", files["rest"], collinear))], "collinear"),
        (
            ["--reference", str(_write(d / "coinc.pos", files["rest"], coincident))],
            "references: sensors Ch11 and Ch13 coincide (0 mm apart)",
        ),
        (
            ["--reference", str(_write(d / "nan.pos", files["rest"], untracked(11)))],
            "only 0 frames with all references tracked (need 25); Ch12 is tracked in 0 of 1000",
        ),
        (
            [
                "--reference",
                str(files["ref"]),
                "--biteplate",
                str(_write(d / "bpnan.pos", files["rest"], untracked(14))),
                "--bp",
                "14,15,16",
            ],
            "biteplate left sensor (channel 15): tracked in only 0 frames",
        ),
    ]
    for extra, match in cases:
        argv = [
            "headcorrect",
            str(files["in"]),
            "--refs",
            "11,12,13",
            *extra,
            "-o",
            str(d / "bad.pos"),
        ]
        _one_line_error(capsys, main(argv), argv, 1, match)
    argv = [
        "headcorrect",
        str(d / "missing.pos"),
        "--refs",
        "11,12,13",
        "--reference",
        str(files["ref"]),
        "-o",
        str(d / "bad.pos"),
    ]
    _one_line_error(capsys, main(argv), argv, 1, "missing.pos")
    argv[-1] = str(d / "no" / "such" / "dir" / "o.pos")
    _one_line_error(capsys, main(argv), argv, 2, "-o: directory")


def test_qa_text_json_and_strict(files, capsys) -> None:
    assert main(["qa", str(files["in"]), "--layout", "medina2022"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"QA {files['in']}: OK") and "TT anterior of TB" in text
    swapped = _write(
        files["dir"] / "swapped.pos",
        files["trial"],
        lambda a: a.__setitem__((slice(None), [0, 4]), a[:, [4, 0]]),
    )
    argv = ["qa", str(files["in"]), str(swapped), "--layout", "medina2022", "--json"]
    assert main(argv) == 0
    reports = json.loads(capsys.readouterr().out)
    assert [r["status"] for r in reports] == ["ok", "fail"]
    assert main([*argv, "--strict"]) == 1
    capsys.readouterr()


def test_qa_without_layout_uses_given_refs(files, capsys) -> None:
    assert main(["qa", str(files["in"]), "--refs", "11,12,13", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert [p["a"] for p in rep["rigidity"]] == ["Ch11", "Ch11", "Ch12"] and rep["anatomy"] == []


@pytest.mark.parametrize(
    "extra, expected, match",
    [
        (["--refs", "11,12,40"], 2, "--refs: channel 40 out of range 1..16"),
        (["--refs", "11,12"], 2, "--refs: 2 reference channels given, at least 3 needed"),
        (["--refs", "11,12,11"], 2, "--refs: channels repeat (11, 12, 11)"),
        (["--rigidity", "0"], 2, "--rigidity: must be positive"),
        (["--layout", "nosuchlayout"], 2, "error: --layout: no built-in layout 'nosuchlayout'"),
    ],
)
def test_qa_bad_options(files, capsys, extra, expected: int, match: str) -> None:
    argv = ["qa", str(files["in"]), *extra]
    _one_line_error(capsys, main(argv), argv, expected, match)


def test_qa_reads_other_formats_and_trial_paths(files, capsys, data_dir) -> None:
    assert main(["qa", str(data_dir / "mview" / "F01_B01_S01_R01_N.mat"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert [s["name"] for s in rep["sensors"]][:3] == ["TR", "TB", "TT"]
    assert rep["head_valid_pct"] is None and rep["status"] == "ok"
    trial_path = str(files["in"].with_suffix(""))  # session/0003 style, no suffix
    assert main(["qa", trial_path, "--layout", "medina2022"]) == 0
    assert capsys.readouterr().out.startswith("QA ")


def test_headcorrect_reuses_a_calibration_record(files, capsys) -> None:
    d = files["dir"]
    first = d / "first.pos"
    bp = ["--biteplate", str(files["bp"]), "--bp", "14,15,16"]
    assert _headcorrect(files, first, *bp) == 0
    again = d / "again.pos"
    record = str(first.with_suffix(".calibration.json"))
    argv = ["headcorrect", str(files["in"]), "--calibration", record, "-o", str(again)]
    assert main(argv) == 0
    assert "in the occlusal frame" in capsys.readouterr().out
    assert np.array_equal(read_pos(again).data, read_pos(first).data)
    bad = d / "notcal.json"
    bad.write_text('{"ref_channels": [11, 12, 13]}', "utf-8")
    cases = [
        (["--calibration", record, "--reference", str(files["ref"])], 2, "give one of"),
        (["--calibration", record, *bp], 2, "--biteplate: the --calibration record"),
        (
            ["--calibration", record, "--refs", "1,2,3"],
            2,
            "made with the references Ch11,Ch12,Ch13, not Ch1,Ch2,Ch3",
        ),
        (["--calibration", str(bad)], 1, "notcal.json: calibration record names no reference"),
        ([], 2, "give one of --reference"),
    ]
    for extra, code, match in cases:
        argv = ["headcorrect", str(files["in"]), *extra, "-o", str(d / "bad.pos")]
        _one_line_error(capsys, main(argv), argv, code, match)


def test_headcorrect_real_ag501_file_with_collinear_references(data_dir, tmp_path, capsys) -> None:
    # artk's AG501 test file counts 1, 2, 3, ...: every sensor lies on one line.
    pos = str(data_dir / "ag50x" / "artk_ag501.pos")
    argv = [
        "headcorrect",
        pos,
        "--refs",
        "11,12,13",
        "--reference",
        pos,
        "-o",
        str(tmp_path / "o.pos"),
    ]
    _one_line_error(capsys, main(argv), argv, 1, "sensors are collinear")
    assert not (tmp_path / "o.pos").exists()


def test_simulated_session_end_to_end(tmp_path, capsys) -> None:
    """``emacap simulate`` → ``headcorrect`` → ``qa``, checked against the ground truth."""
    from emacap.calibration import kabsch_svd
    from emacap.simulators import GroundTruth

    d = tmp_path / "s"
    assert main(["simulate", "--out", str(d), "--trials", "2", "--seconds", "4"]) == 0
    out = tmp_path / "c.pos"
    argv = ["headcorrect", str(d / "trials" / "0002.pos"), "--refs", "11,12,13"]
    assert main([*argv, "--reference", str(d / "trials" / "0001.pos"), "-o", str(out)]) == 0
    truth = GroundTruth.load(d / "trials" / "0002.truth.npz")
    edge = 125  # the zero-phase filters' edge transients
    want = truth.positions_head[edge:-edge, :10].astype(np.float64)

    def rigid_misfit(pos: np.ndarray) -> float:
        """rms (mm) left after the best single rigid map of the truth onto ``pos``."""
        got = pos[edge:-edge, :10].astype(np.float64)
        r, t = kabsch_svd(want.reshape(1, -1, 3), got.reshape(1, -1, 3))
        return float(np.sqrt(np.mean((got - (want @ r[0].T + t[0])) ** 2) * 3))

    # Head motion removed: one rigid map relates the output to the head-frame truth.
    assert rigid_misfit(np.asarray(read_pos(d / "trials" / "0002.pos").data[:, :, :3])) > 2.0
    assert rigid_misfit(np.asarray(read_pos(out).data[:, :, :3])) < 0.2
    capsys.readouterr()
    assert main(["qa", str(d / "0002"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "ok"
    assert main(["qa", str(out), "--layout", "medina2022"]) == 0  # the session's layout
    text = capsys.readouterr().out
    assert text.startswith(f"QA {out}: OK") and "UL above LL" in text


def test_qa_of_a_session_folder_reports_every_trial(tmp_path, capsys) -> None:
    d = tmp_path / "s"
    assert main(["simulate", "--out", str(d), "--trials", "2", "--seconds", "2"]) == 0
    capsys.readouterr()
    assert main(["qa", str(d), "--json"]) == 0
    assert [r["source"].rsplit("/", 1)[-1] for r in json.loads(capsys.readouterr().out)] == [
        "0001.pos",
        "0002.pos",
    ]
    # A broken trial is named on one line; the others are still checked; exit 1.
    (d / "trials" / "0003.pos").write_bytes((d / "trials" / "0001.pos").read_bytes()[:1000])
    assert main(["qa", str(d)]) == 1
    cap = capsys.readouterr()
    assert cap.out.count("QA ") == 2
    assert cap.err.count("\n") == 1 and "0003.pos: byte" in cap.err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["qa", str(empty)]) == 2
    assert "no NNNN.pos trials" in capsys.readouterr().err


# ------------------------------------------------- a simulated biteplate session


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sim")
    argv = ["simulate", "--out", str(d), "--trials", "2", "--seconds", "4", "--seed", "7"]
    assert main([*argv, "--biteplate"]) == 0
    return d


def _bp_argv(sim: Path, bp: str, out: Path) -> list[str]:
    ref = str(sim / "trials" / "0001.pos")
    return ["headcorrect", str(sim / "trials" / "0002.pos"), "--refs", "11,12,13", "--reference", ref,
            "--biteplate", ref, "--bp", bp, "-o", str(out)]  # fmt: skip


@pytest.mark.parametrize(
    "bp, match",
    [
        ("14,16,15", "--bp: biteplate sensors 15 and 16 look swapped: "),
        ("15,14,16", "--bp: biteplate sensors 14 and 15 look swapped: "),
        ("16,14,15", "--bp: the biteplate sensors are out of order: "),
    ],
)
def test_headcorrect_refuses_a_biteplate_in_the_wrong_order(sim, capsys, bp, match) -> None:
    out = sim / "wrong.pos"
    argv = _bp_argv(sim, bp, out)
    err = _one_line_error(capsys, main(argv), argv, 2, match)
    assert err.rstrip().endswith("the order front, left, right that fits is 14, 15, 16")
    assert not out.exists() and not out.with_suffix(".calibration.json").exists()


def test_right_biteplate_order_passes_and_qa_reads_the_frame_from_the_file(sim, capsys) -> None:
    out = sim / "good.pos"
    assert main(_bp_argv(sim, "14,15,16", out)) == 0
    capsys.readouterr()
    rec = read_recording(out)
    assert rec.frame.value == "occlusal"
    assert rec.layout.names == read_recording(sim / "trials" / "0002.pos").layout.names
    assert main(["qa", str(out), "--layout", "medina2022"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"QA {out}: OK") and "anatomy (occlusal frame)" in text


def test_qa_flags_upside_down_data(sim, capsys) -> None:
    # The case of issue 8: a biteplate with left and right swapped turned the data
    # upside down (UL below LL) and qa said "UL above LL holds in 100.0% [ok]".
    good = sim / "good2.pos"
    assert main(_bp_argv(sim, "14,15,16", good)) == 0
    calib = _mirrored(SessionCalibration.load(good.with_suffix(".calibration.json")))
    upside = sim / "upside.pos"
    write_recording(upside, calib.correct(read_recording(sim / "trials" / "0002.pos")))
    capsys.readouterr()
    assert main(["qa", str(upside), "--layout", "medina2022", "--strict"]) == 1
    text = capsys.readouterr().out
    assert text.startswith(f"QA {upside}: FAIL") and "anatomy (occlusal frame)" in text
    lines = {ln.split(" holds")[0].strip(): ln for ln in text.splitlines() if " holds in " in ln}
    assert lines["UL above LL"].endswith("[fail]") and lines["LMA left of RMA"].endswith("[fail]")


def _with_lost_reference(files: dict, name: str, how: str) -> Path:
    def mutate(a: np.ndarray) -> None:
        if how == "untracked":
            a[150:, 11, :3] = np.nan  # Ch12 lost for the last 80% of the trial
        else:
            a[150:, 11, :3] += 14.0  # Ch12 came loose: 14 mm off the others

    return _write(files["dir"] / name, files["trial"], mutate)


@pytest.mark.parametrize(
    "how, cause, shown",
    [
        ("untracked", "fewer than 3 references tracked: Ch12 untracked in 80.0% of frames", ""),
        (
            "loose",
            "references Ch11, Ch12, Ch13 are not rigid with the reference pose: median "
            "fit residual",
            "> --max-residual 1.5 mm",
        ),
    ],
)
def test_headcorrect_refuses_a_mostly_uncorrected_result(files, capsys, how, cause, shown) -> None:
    trial = _with_lost_reference(files, f"lost_{how}.pos", how)
    out = files["dir"] / f"partial_{how}.pos"
    argv = ["headcorrect", str(trial), "--refs", "11,12,13", "--reference", str(files["ref"]),
            "--no-filter", "-o", str(out)]  # fmt: skip
    err = _one_line_error(capsys, main(argv), argv, 1, "only 20.0% of frames could be head-")
    assert f"(600 not): {cause}" in err and shown in err and "max_residual_mm" not in err
    assert not out.exists()
    argv[-2:] = ["--allow-partial", "-o", str(out)]
    assert main(argv) == 0
    assert "600 frames not correctable" in capsys.readouterr().out
    record = json.loads(out.with_suffix(".calibration.json").read_text())
    assert (
        record["corrected_fraction"] == pytest.approx(0.2) and cause in record["head_invalid_cause"]
    )


def test_headcorrect_does_not_replace_outputs_without_force(files, capsys) -> None:
    out = files["dir"] / "kept.pos"
    assert _headcorrect(files, out) == 0
    sidecar = out.with_suffix(".calibration.json")
    before = out.read_bytes(), sidecar.read_bytes()
    argv = ["headcorrect", str(files["in"]), "--refs", "11,12,13", "--reference",
            str(files["ref"]), "--ref-duration", "2", "-o", str(out)]  # fmt: skip
    _one_line_error(capsys, main(argv), argv, 2, f"-o: {out} exists; --force replaces it")
    out.unlink()  # the record alone is protected too
    _one_line_error(capsys, main(argv), argv, 2, f"-o: {sidecar} exists; --force replaces it")
    assert not out.exists() and sidecar.read_bytes() == before[1]
    assert main([*argv, "--force"]) == 0
    assert (
        json.loads(sidecar.read_text())["reference_pose"]["segment_s"]
        != json.loads(before[1])["reference_pose"]["segment_s"]
    )


def test_library_errors_name_the_options_on_the_command_line(files, capsys) -> None:
    trial = _write(
        files["dir"] / "no12.pos",
        files["trial"],
        lambda a: a.__setitem__((slice(None), 11, slice(0, 3)), np.nan),
    )
    argv = ["headcorrect", str(trial), "--reference", str(files["ref"]), "--refs",
            "11,12,13", "-o", str(files["dir"] / "none.pos")]  # fmt: skip
    err = _one_line_error(capsys, main(argv), argv, 1, "no frame could be head-corrected: ")
    assert "Ch12 untracked in 100.0% of frames; check --refs and the reference recording" in err


def test_qa_wrong_layout_is_one_usage_error_for_many_trials(files, capsys) -> None:
    argv = ["qa", str(files["in"]), str(files["ref"]), "--layout", "nosuch"]
    _one_line_error(capsys, main(argv), argv, 2, "error: --layout: no built-in layout 'nosuch'")


def test_headcorrect_warns_when_refs_name_articulators(tmp_path, capsys) -> None:
    """Tongue sensors given as --refs: one warning line (qa's rule), then the run goes on."""
    s = synth(3.0, head_deg=10, head_mm=10, articulate_mm=0.0, seed=4)  # rigid tongue
    trial = tmp_path / "t.pos"
    write_recording(trial, s.recording)  # V003: the medina2022 names and roles
    argv = ["headcorrect", str(trial), "--refs", "TD,BR,BL", "--reference", str(trial)]
    assert main([*argv, "-o", str(tmp_path / "o.pos")]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith("emacap headcorrect: warning: --refs: TD (Ch1), BR (Ch3), BL (Ch4) "
                          "the layout calls articulator(s), not references"), err  # fmt: skip
    # the layout's own references, or plain channel numbers of an unnamed layout: no warning
    argv = ["headcorrect", str(trial), "--refs", "UI,LMA,RMA", "--reference", str(trial)]
    assert main([*argv, "-o", str(tmp_path / "o2.pos")]) == 0
    assert capsys.readouterr().err == ""
