"""``emacap plot trial|sync|qa`` on a simulated session and the mview sample, good and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from emacap.cli.main import main

MVIEW = Path(__file__).parent / "data" / "mview" / "F01_B01_S01_R01_N.mat"


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--out", str(out), "--trials", "1", "--seconds", "4"]) == 0
    return out


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _assert_png(path: Path, width: int, height: int | None = None) -> None:
    img = imread(str(path))
    assert img.shape[1] == width
    if height is not None:
        assert img.shape[0] == height
    assert float(np.asarray(img[:, :, :3]).std()) > 0.05  # not blank


def test_plot_trial_sim(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.png"
    argv = ["plot", "trial", str(session / "trials" / "0001.pos"), "-o", str(out), "--dpi", "50"]
    rc, stdout, err = _run(capsys, argv + ["--sensors", "TT,TB,UL", "--start", "1", "--end", "3"])
    assert rc == 0, err
    assert stdout.startswith(f"wrote {out} (640×")
    _assert_png(out, 640)


def test_plot_trial_mview(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m.png"
    argv = ["plot", "trial", str(MVIEW), "-o", str(out), "--dpi", "40", "--sensors", "TT,UL"]
    rc, stdout, err = _run(capsys, argv)
    assert rc == 0, err
    _assert_png(out, 512)


def test_plot_sync(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s.png"
    pos, wav = session / "trials" / "0001.pos", session / "trials" / "0001.wav"
    argv = ["plot", "sync", "--pos", str(pos), "--wav", str(wav), "-o", str(out), "--dpi", "50"]
    rc, _, err = _run(capsys, argv + ["--sync-channel", "2"])
    assert rc == 0, err
    _assert_png(out, 640, 400)


def test_plot_qa(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "q.png"
    rc, _, err = _run(capsys, ["plot", "qa", str(session / "0001"), "-o", str(out), "--dpi", "50"])
    assert rc == 0, err
    _assert_png(out, 640, 400)


def test_plot_without_kind_prints_help(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(capsys, ["plot"])
    assert rc == 2 and "trial" in out and "sync" in out and "qa" in out


@pytest.mark.parametrize(
    ("args", "rc", "message"),
    [
        (["trial", "{missing}"], 1, "cannot read"),
        (["trial", "{pos}", "--sensors", "TT,XX"], 2, "--sensors: no channel 'XX'"),
        (["trial", "{pos}", "--start", "2", "--end", "2"], 2, "empty time range"),
        (["trial", "{pos}", "--start", "60"], 2, "outside the trial"),
        (["trial", "{wav}"], 1, "holds audio, not positions"),
        (["trial", "{truncated}"], 1, "0001.pos"),
        (["trial", "{pos}", "--dpi", "5000"], 2, "--dpi 5000"),
        (["trial", "{pos}", "-o", "{nodir}"], 2, "does not exist"),
        (["trial", "{pos}", "-o", "{jpg}"], 2, "PNG"),
        (
            ["sync", "--pos", "{pos}", "--wav", "{wav}", "--sync-channel", "5"],
            2,
            "--sync-channel 5",
        ),
        (["sync", "--pos", "{pos}", "--wav", "{pos}"], 1, "cannot read audio"),
        (["sync", "--pos", "{pos}", "--wav", "{wav}", "--pulse-period", "0"], 2, "--pulse-period"),
        (
            ["sync", "--pos", "{pos}", "--wav", "{wav}", "--start-offset", "nan"],
            2,
            "--start-offset",
        ),
        (
            ["sync", "--pos", "{pos}", "--wav", "{wav}", "--sync-channel", "1"],
            1,
            "0001.wav: cannot",
        ),
        (
            ["sync", "--pos", "{pos}", "--wav", "{wav}", "--sync-channel", "0"],
            2,
            "--sync-channel 0: the audio has 2 channel(s), numbered 1..2",
        ),
        (["qa", "{pos}", "--refs", "11,12,99"], 2, "--refs: channel 99 out of range"),
        (["qa", "{missing}"], 1, "cannot read"),
        (["qa", "{session}"], 1, "a session folder, not one recording"),
    ],
)
def test_plot_bad_input_is_one_line(
    session: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    args: list[str],
    rc: int,
    message: str,
) -> None:
    pos = session / "trials" / "0001.pos"
    truncated = tmp_path / "0001.pos"
    truncated.write_bytes(pos.read_bytes()[:-10])  # a partial last sample
    names = {
        "missing": str(tmp_path / "nope.pos"),
        "session": str(session),
        "pos": str(pos),
        "wav": str(session / "trials" / "0001.wav"),
        "truncated": str(truncated),
        "nodir": str(tmp_path / "no" / "x.png"),
        "jpg": str(tmp_path / "x.jpg"),
    }
    argv = ["plot"] + [a.format(**names) for a in args]
    if "-o" not in argv:
        argv += ["-o", str(tmp_path / "out.png")]
    code, stdout, err = _run(capsys, argv)
    assert code == rc, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("emacap plot: error: "), err
    assert message in lines[0]
    assert "Traceback" not in err and stdout == ""
    assert not (tmp_path / "out.png").exists()


def test_plot_trial_warns_of_cut_off_audio_and_partial_samples(
    session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A WAV cut off by a crash and a .pos with a partial last sample still plot, with one
    warning line each, instead of quietly drawing less audio or failing."""
    pos = tmp_path / "0001.pos"
    pos.write_bytes((session / "trials" / "0001.pos").read_bytes()[:-10])
    (tmp_path / "0001.wav").write_bytes((session / "trials" / "0001.wav").read_bytes()[:50_000])
    out = tmp_path / "t.png"
    argv = ["plot", "trial", str(pos), "-o", str(out), "--dpi", "40", "--sensors", "TT"]
    rc, _, err = _run(capsys, argv + ["--lenient"])
    assert rc == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 2 and all(ln.startswith("emacap plot: warning: ") for ln in lines)
    assert "dropping the partial sample" in lines[0]
    assert (
        "0001.wav" in lines[1] and "truncated" in lines[1] and "plotted what is there" in lines[1]
    )
    _assert_png(out, 512)


def test_building_the_parser_does_not_import_matplotlib() -> None:
    """``emacap --help`` stays fast: matplotlib is imported only when a figure is drawn."""
    import subprocess
    import sys

    code = (
        "import sys; from emacap.cli.main import build_parser; build_parser(); "
        "print('matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
