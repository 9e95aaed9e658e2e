"""``emacap export --format corpus|bids|hf``: each format's options, the BIDS
branch, and ``--scheduler`` reaching the library as ``scheduler``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from emacap.cli.main import main
from emacap.cli.simulate import write_session
from emacap.simulators import SimConfig

TRIALS = 3


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli-export") / "session"
    write_session(out, SimConfig(seed=4), TRIALS, 1.0)
    return out


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(["export", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize(("fmt", "option"), [
    ("bids", ["--ema-shape", "flat"]), ("bids", ["--split", "0.8"]),
    ("bids", ["--no-headcorrect"]), ("bids", ["--landmarks", "TT"]),
    ("bids", ["--scheduler", "tcp://127.0.0.1:1"]), ("hf", ["--textgrid"]),
])  # fmt: skip
def test_options_of_another_format(fmt: str, option: list[str], session: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    rc, _, err = _run(capsys, str(session), "--format", fmt, "--out", str(tmp_path / "o"), *option)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert f"{option[0]}: not for --format {fmt}" in err
    assert not (tmp_path / "o").exists()


def test_format_bids(session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bids"
    rc, stdout, err = _run(capsys, str(session), "--format", "bids", "--out", str(out),
                           "--textgrid")  # fmt: skip
    assert rc == 0, err
    assert stdout.strip() == (f"wrote {TRIALS} recording(s) of 1 subject(s) in 1 session(s) "
                              f"as a BIDS dataset to {out}")  # fmt: skip
    assert len(list(out.rglob("*_motion.tsv"))) == TRIALS
    assert len(list(out.rglob("*_labels.TextGrid"))) == TRIALS
    rc, stdout, err = _run(capsys, str(session), "--format", "bids", "--out", str(out),
                           "--json", "--force")  # fmt: skip
    assert rc == 0, err
    assert json.loads(stdout)["recordings"] == TRIALS
    rc, _, err = _run(capsys, str(session), "--format", "bids", "--out", str(out))
    assert rc == 2 and "--force" in err and len(err.strip().splitlines()) == 1
    rc, _, err = _run(capsys, "--check", str(out), "--format", "bids")
    assert rc == 2 and "checked by the bids-validator" in err


@pytest.mark.parametrize("fmt", ["corpus", "hf"])
def test_scheduler_reaches_the_export(fmt: str, session: Path, tmp_path: Path,
                                      monkeypatch: pytest.MonkeyPatch,
                                      capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    pytest.importorskip("dask.distributed")
    if fmt == "hf":
        pytest.importorskip("datasets")
    import emacap.export.distributed as distributed

    monkeypatch.setattr(distributed, "CONNECT_TIMEOUT_S", 0.3)
    address = "tcp://127.0.0.1:9"  # the discard port: nothing answers
    rc, _, err = _run(capsys, str(session), "--format", fmt, "--out", str(tmp_path / "o"),
                      "--scheduler", address)  # fmt: skip
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert f"--scheduler: cannot reach a Dask scheduler at {address}" in err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.")]  # hf: no leftovers
