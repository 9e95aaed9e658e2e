"""``emacap palate``: a simulated session, traced with its biteplate calibration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from emacap.calibration import PalateTrace
from emacap.cli.main import main


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("pal")
    assert main(["simulate", "--out", str(d), "--trials", "2", "--seconds", "6", "--biteplate"]) == 0
    hc = ["headcorrect", str(d / "trials" / "0002.pos"), "--refs", "11,12,13", "--reference",
          str(d / "trials" / "0001.pos")]
    assert main([*hc, "--biteplate", str(d / "trials" / "0001.pos"), "--bp", "14,15,16",
                 "-o", str(d / "occ.pos")]) == 0
    assert main([*hc, "-o", str(d / "head.pos")]) == 0
    return d


def test_trace_is_the_occlusal_frame_path_of_the_sensor(session, capsys) -> None:
    out = session / "palate.json"
    capsys.readouterr()
    argv = ["palate", str(session / "trials" / "0002.pos"), "--channel", "TT",
            "--calibration", str(session / "occ.calibration.json"), "-o", str(out), "--json"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["sensor"] == "TT" and summary["channel"] == 5
    trace = PalateTrace.load(out)
    assert trace.channel == 4 and len(trace.points) == summary["points"] > 1000
    # The traced points are the sensor as headcorrect puts it in the occlusal frame.
    from emacap.formats import read_pos

    occ = np.asarray(read_pos(session / "occ.pos").data[:, 4, :3], np.float64)
    assert np.nanmedian(np.abs(np.median(trace.points, 0) - np.nanmedian(occ, 0))) < 0.5
    # The contour runs posterior → anterior, within the points' x range, at their top.
    x, z = trace.contour.T
    assert np.all(np.diff(x) > 0)
    assert trace.points[:, 0].min() - 1 <= x[0] and x[-1] <= trace.points[:, 0].max() + 1
    assert np.median(z) > np.median(trace.points[:, 2])


def test_bad_input_is_one_line(session, capsys) -> None:
    base = ["palate", str(session / "trials" / "0002.pos"), "-o", str(session / "p.json")]
    cases = [
        (["--channel", "TT", "--calibration", str(session / "head.calibration.json")], 1,
         "no occlusal frame"),
        (["--channel", "99", "--calibration", str(session / "occ.calibration.json")], 2,
         "--channel: channel 99 out of range"),
        (["--channel", "TT", "--calibration", str(session / "missing.json")], 1,
         "missing.json"),
        (["--channel", "TT", "--calibration", str(session / "occ.calibration.json"),
          "--band", "0"], 2, "--band"),
    ]
    for extra, code, match in cases:
        capsys.readouterr()
        assert main([*base, *extra]) == code
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1 and "Traceback" not in err


def test_an_existing_trace_is_kept_without_force(session, capsys) -> None:
    out = session / "kept.json"
    out.write_text("{}\n", "utf-8")
    argv = ["palate", str(session / "trials" / "0002.pos"), "--channel", "TT",
            "--calibration", str(session / "occ.calibration.json"), "-o", str(out)]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"--out: {out} exists; --force replaces it" in err and err.count("\n") == 1
    assert out.read_text("utf-8") == "{}\n"
    assert main([*argv, "--force"]) == 0
    assert PalateTrace.load(out).channel == 4

