"""A session's own trial files (``trials/NNNN.h5``) are read by every file command
(info, convert, qa, plot) and by ``emacap.read_recording``, as ``view`` reads them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import emacap
from emacap.acquisition import read_trial_file
from emacap.cli.main import main
from emacap.errors import FormatError
from emacap.formats import read_recording as read_file
from emacap.simulators import SimConfig
from emacap.simulators.session_writer import write_session


@pytest.fixture(scope="module")
def h5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("h5") / "S"
    write_session(out, SimConfig(seed=5), 2, 3.0)  # 3 s: pulses for a sync record
    return out / "trials" / "0001.h5"


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_the_library_reads_a_session_trial_and_the_format_layer_says_who_does(h5: Path) -> None:
    rec = emacap.read_recording(h5)
    data = read_trial_file(h5)
    np.testing.assert_array_equal(rec.frames.positions, data.frames.positions)
    assert rec.layout.names == data.layout.names and rec.info.sync is not None
    with pytest.raises(FormatError, match=r"0001\.h5.*emacap\.read_recording reads it"):
        read_file(h5)


def test_info_qa_convert_and_plot_read_a_session_trial(h5: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    code, out, err = _run(capsys, "info", str(h5), "--json")
    assert code == 0, err
    report = json.loads(out)
    assert report["format"] == "h5" and report["n_samples"] == len(read_trial_file(h5).frames)
    code, out, err = _run(capsys, "qa", str(h5))
    assert code in (0, 1) and "unknown file format" not in err and out, err
    code, _, err = _run(capsys, "convert", str(h5), str(tmp_path / "t.pos"))
    assert code == 0, err
    back = read_file(tmp_path / "t.pos")
    np.testing.assert_allclose(back.frames.positions, read_trial_file(h5).frames.positions,
                               atol=1e-4)  # fmt: skip
    assert (tmp_path / "t.wav").is_file()
    code, _, err = _run(capsys, "plot", "trial", str(h5), "-o", str(tmp_path / "p.png"))
    assert code == 0 and (tmp_path / "p.png").stat().st_size > 0, err


def test_a_damaged_h5_is_one_line_naming_the_file(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    bad = tmp_path / "0001.h5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)) * 8)
    for cmd in ("info", "qa"):
        code, _, err = _run(capsys, cmd, str(bad))
        lines = err.strip().splitlines()
        assert code == 1 and len(lines) == 1 and "0001.h5" in lines[0], (cmd, err)
        assert "Traceback" not in err
