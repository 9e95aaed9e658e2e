"""A lab's Carstens folder, as its AG501 writes it, through info, sync check, qa, view and
export with no option but ``--layout`` (a layout naming only the channels in use): the
unplugged channels are unused everywhere and in no output (the real-labs issue)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from carstens import LAB_LAYOUT_TOML, write_carstens_folder

from emacap.cli.main import main

UNPLUGGED_NAMES = tuple(f"Ch{c}" for c in range(10, 17))


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("lab")
    folder = write_carstens_folder(root / "ag501", n_trials=3, frames=600)
    layout = root / "ours.toml"
    # the lab names channels 1-9 only; 10-16 are whatever the data says (all zeros)
    layout.write_text(LAB_LAYOUT_TOML.split("\n[[channels]]\nchannel = 10")[0], "utf-8")
    return folder.path, layout


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _mentions_unplugged(text: str) -> list[str]:
    return [n for n in UNPLUGGED_NAMES if f'"{n}"' in text or f" {n} " in text]


def test_info_lists_the_unplugged_channels_as_unused(lab, capsys) -> None:
    folder, layout = lab
    rc, out, err = _run(capsys, "info", "--json", "--layout", str(layout), str(folder / "0001.pos"))
    assert rc == 0, err
    rep = json.loads(out)
    roles = {c["name"]: c["role"] for c in rep["channels"]}
    assert all(roles[n] == "unused" for n in UNPLUGGED_NAMES)
    assert [n for n, r in roles.items() if r == "reference"] == ["RM", "LM", "NOSE"]
    rc, out, err = _run(capsys, "info", "--layout", str(layout), str(folder))
    assert rc == 0 and "3 trials" in out, err


def test_sync_check_is_device_locked(lab, capsys) -> None:
    folder, layout = lab
    rc, out, err = _run(capsys, "sync", "check", "--layout", str(layout), "--json",
                        "--pos", str(folder / "0002.pos"), "--wav", str(folder / "0002.wav"))  # fmt: skip
    assert rc == 0, err
    rep = json.loads(out)
    assert rep["model"]["segments"][0]["method"] == "device"


def test_qa_judges_the_sensors_in_use_only(lab, capsys) -> None:
    folder, layout = lab
    rc, out, err = _run(capsys, "qa", "--json", "--layout", str(layout), str(folder))
    assert rc == 0, err
    reports = json.loads(out)
    assert len(reports) == 3
    for rep in reports:
        names = [s["name"] for s in rep["sensors"]]
        assert names == ["RM", "LM", "NOSE", "TT", "TB", "TD", "UL", "LL", "JAW"]
        rules = {c["rule"] for c in rep["anatomy"]}  # by canonical names: TD, LI …
        assert {"TT anterior of TB", "TB anterior of TD", "UL above LL"} <= rules
    assert not _mentions_unplugged(out)


def test_view_draws_the_folder(lab, tmp_path) -> None:
    # the real command in its own process, as an operator runs it (its Qt objects are
    # not this test process's to tear down)
    folder, layout = lab
    shot = tmp_path / "view.png"
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    run = subprocess.run([sys.executable, "-m", "emacap", "view", str(folder), "--layout",
                          str(layout), "--screenshot", str(shot)], env=env,
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert shot.stat().st_size > 10_000


def test_export_with_the_layout_alone(lab, tmp_path, capsys) -> None:
    folder, layout = lab
    out = tmp_path / "corpus"
    rc, text, err = _run(capsys, "export", str(folder), "--layout", str(layout), "--out", str(out),
                         "--json")  # fmt: skip
    assert rc == 0, err
    report = json.loads(text)
    assert report["exported"] == 3 and not report["skipped"]
    meta = json.loads((out / "corpus.json").read_text("utf-8"))
    assert meta["landmarks"] == ["TT", "TB", "TD", "UL", "LL", "JAW"]  # the lab's articulators
    assert meta["frame"]["name"] == "head"
    assert any("lacks" in n["note"] for n in report["notes"])
    for name in ("corpus.json", "manifest.jsonl", "stats.json"):
        assert not _mentions_unplugged((out / name).read_text("utf-8")), name


@pytest.mark.parametrize("fmt", ["hf", "bids"])
def test_the_other_export_formats_take_the_layout(lab, tmp_path, capsys, fmt) -> None:
    folder, layout = lab
    out = tmp_path / fmt
    rc, _, err = _run(capsys, "export", str(folder), "--layout", str(layout), "--format", fmt,
                      "--out", str(out), "--workers", "1")  # fmt: skip
    assert rc == 0, err
    if fmt == "hf":
        meta = json.loads((out / "corpus.json").read_text("utf-8"))
        assert meta["landmarks"] == ["TT", "TB", "TD", "UL", "LL", "JAW"]
    else:
        channels = next(out.rglob("*_channels.tsv")).read_text("utf-8")
        assert "RM_x" in channels and "JAW_x" in channels
