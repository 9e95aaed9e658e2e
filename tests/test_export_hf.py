"""Hugging Face export: ``emacap export --format hf`` loaded back with
``datasets.load_from_disk`` and compared with the corpus of the same sources."""

from __future__ import annotations

import json
import shutil
import socket
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import soundfile as sf
from hypothesis import given, settings
from hypothesis import strategies as st

from emacap.cli.main import main
from emacap.cli.simulate import write_session
from emacap.errors import UsageError
from emacap.export import Corpus, ExportSettings, export_corpus
from emacap.export.hf import COLUMNS, HF_FILES, check_hf, corpus_to_hf, export_hf
from emacap.simulators import SimConfig

datasets = pytest.importorskip("datasets")
pa = pytest.importorskip("pyarrow")

TRIALS, SECONDS = 5, 1.0
SETTINGS = ExportSettings(group_by="trial")


def _no_network(*args: object, **kwargs: object) -> None:
    raise AssertionError(f"network connection attempted: {args}")


@pytest.fixture(autouse=True)
def _offline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("hf")
    session = root / "session"
    write_session(session, SimConfig(seed=3), TRIALS, SECONDS)
    export_corpus([session], root / "corpus", SETTINGS, workers=1)
    # Connections refused while the dataset is written: nothing may reach the hub.
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(socket.socket, "connect", _no_network)
        mp.setattr(socket, "create_connection", _no_network)
        export_hf([session], root / "hf", SETTINGS, workers=1)
    return {"session": session, "corpus": root / "corpus", "hf": root / "hf"}


def _load(path: Path) -> Any:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(socket.socket, "connect", _no_network)
        mp.setattr(socket, "create_connection", _no_network)
        return datasets.load_from_disk(str(path))


def test_splits_rows_and_arrays_equal_the_corpus(exported: dict[str, Path]) -> None:
    corpus, dd = Corpus(exported["corpus"]), _load(exported["hf"])
    assert sorted(dd) == ["test", "train"]
    for split in ("train", "test"):
        listed = (exported["corpus"] / f"{split}.lst").read_text().split()
        rows = dd[split].with_format("numpy")
        assert list(rows["id"]) == listed and listed
        for row in rows:
            uid, entry = str(row["id"]), corpus.entry(str(row["id"]))
            ema = np.load(exported["corpus"] / "ema" / f"{uid}.npy")
            assert row["ema"].dtype == np.float32 and np.array_equal(row["ema"], ema)
            wav, rate = sf.read(exported["corpus"] / "audio" / f"{uid}.wav", dtype="float32")
            assert row["audio"]["array"].dtype == np.float32
            assert np.array_equal(row["audio"]["array"], wav)
            assert int(row["audio"]["sampling_rate"]) == rate == 16000
            for key in ("text", "subject", "session", "trial", "n_frames", "n_audio"):
                assert row[key] == entry[key], key
            assert row["sync_offset_s"] == entry["sync"]["offset_s"]
            assert bool(row["sync_assumed"]) is entry["sync"]["assumed"]
            assert row["qa_nan_frames"] == entry["qa"]["nan_frames"]
            assert list(row["notes"]) == entry["notes"]
    features = dd["train"].features
    assert features["ema"] == datasets.Array3D(shape=(None, 10, 3), dtype="float32")
    assert list(features) == ["id", "text", "subject", "session", "trial", "audio", "ema",
                              *(c for c, _, _ in COLUMNS), "notes"]  # fmt: skip


def test_corpus_records_and_stats_survive(exported: dict[str, Path]) -> None:
    # The same sources and settings give the same corpus bytes, so the copies
    # beside the splits are exactly the corpus's files.
    for name in HF_FILES:
        assert (exported["hf"] / name).read_bytes() == (exported["corpus"] / name).read_bytes()
    info = _load(exported["hf"])["test"].info
    record = json.loads(info.description.splitlines()[-1])
    stats = json.loads((exported["corpus"] / "stats.json").read_text())
    corpus = json.loads((exported["corpus"] / "corpus.json").read_text())
    assert record["stats"]["mean"] == stats["mean"] and record["stats"]["std"] == stats["std"]
    assert record["settings"] == corpus["settings"] and record["landmarks"] == corpus["landmarks"]
    assert record["frame"] == corpus["frame"] and record["units"] == "mm"
    assert "TD, TB, BR, BL, TT, UL, LC, LL, LI, LJ" in info.description
    assert not [p for p in exported["hf"].parent.iterdir() if p.name.startswith(".hf.")]


def test_flat_corpus_and_an_empty_test_split(exported: dict[str, Path], tmp_path: Path) -> None:
    settings = ExportSettings(ema_shape="flat", train_fraction=1.0)
    export_corpus([exported["session"]], tmp_path / "c", settings, workers=1)
    tmp_path.chmod(0o750)  # (mkdtemp's folders are 0700)
    seen: list[tuple[int, list[int]]] = []

    def bar(items, total):  # noqa: ANN001, ANN202
        # the staging folder, while it is written: as open as the folder it is in
        seen.append((total, [p.stat().st_mode & 0o777 for p in tmp_path.glob(".hf.*")]))
        yield from items

    report = corpus_to_hf(tmp_path / "c", tmp_path / "hf", progress=bar)
    assert (report.exported, report.train, report.test) == (TRIALS, TRIALS, 0)
    assert seen == [(TRIALS, [0o750])]
    dd = _load(tmp_path / "hf")
    assert len(dd["test"]) == 0
    assert dd["train"].features["ema"] == datasets.Array2D(shape=(None, 30), dtype="float32")
    row = dd["train"].with_format("numpy")[0]
    assert np.array_equal(row["ema"], np.load(tmp_path / "c" / "ema" / f"{row['id']}.npy"))


def test_output_is_never_replaced_silently(exported: dict[str, Path], tmp_path: Path) -> None:
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    for force in (False, True):  # not a dataset: refused even with force
        with pytest.raises(UsageError, match="holds no saved dataset"):
            corpus_to_hf(exported["corpus"], other, force=force)
    assert (other / "keep.txt").read_text() == "mine" and len(list(other.iterdir())) == 1
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="is a file"):
        corpus_to_hf(exported["corpus"], tmp_path / "file")
    ds_dir = tmp_path / "ds"
    corpus_to_hf(exported["corpus"], ds_dir)
    with pytest.raises(UsageError, match="force=True replaces it"):
        corpus_to_hf(exported["corpus"], ds_dir)
    (ds_dir / "stale.txt").write_text("old")
    corpus_to_hf(exported["corpus"], ds_dir, force=True)
    assert not (ds_dir / "stale.txt").exists() and (ds_dir / "dataset_dict.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "file", "notes"]
    with pytest.raises(UsageError, match="textgrid"):
        export_hf([exported["session"]], tmp_path / "tg", ExportSettings(textgrid=True))


def test_without_datasets_the_extra_is_named(exported: dict[str, Path], tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    monkeypatch.setitem(sys.modules, "datasets", None)  # import datasets → ImportError
    with pytest.raises(UsageError, match=r"pip install 'emacap\[hf\]'"):
        corpus_to_hf(exported["corpus"], tmp_path / "x")
    rc = main(["export", str(exported["session"]), "--format", "hf", "--out", str(tmp_path / "y")])
    err = capsys.readouterr().err
    assert rc == 2 and "--format: hf needs" in err and "emacap[hf]" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "y").exists()


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(["export", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_format_hf(exported: dict[str, Path], tmp_path: Path,
                       capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "hf"
    rc, stdout, err = _run(capsys, str(exported["session"]), "--format", "hf", "--out", str(out),
                           "--group-by", "trial", "--workers", "1", "--json")  # fmt: skip
    assert rc == 0, err
    report = json.loads(stdout)
    assert (report["out"], report["exported"]) == (str(out), TRIALS)
    dd = _load(out)
    assert list(dd["train"]["id"]) == (exported["corpus"] / "train.lst").read_text().split()
    rc, _, err = _run(capsys, str(exported["session"]), "--format", "hf", "--out", str(out))
    assert rc == 2 and "--force replaces it" in err and len(err.strip().splitlines()) == 1
    rc, stdout, err = _run(capsys, "--check", str(out))
    assert rc == 0 and stdout.strip() == f"{out}: {TRIALS} utterance(s), ok", err
    stats = json.loads((out / "stats.json").read_text())
    stats["mean"][0][0] += 1.0
    (out / "stats.json").write_text(json.dumps(stats))
    rc, stdout, err = _run(capsys, "--check", str(out))
    assert rc == 1 and "problem: stats.json is not the mean and std" in stdout
    rc, _, err = _run(capsys, "--check", str(out), "--probe")
    assert rc == 2 and "--probe: only for a corpus folder" in err


def test_check_finds_what_differs_from_the_corpus(exported: dict[str, Path], tmp_path: Path) -> None:
    assert check_hf(exported["hf"]).ok
    ds_dir = tmp_path / "hf"
    shutil.copytree(exported["hf"], ds_dir)
    lines = [json.loads(line) for line in (ds_dir / "manifest.jsonl").read_text().splitlines()]
    first = next(e for e in lines if e["split"] == "train")
    offset = first["sync"]["offset_s"]
    first["n_frames"] += 1
    first["sync"]["offset_s"] = offset + 0.25
    (ds_dir / "manifest.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    problems = check_hf(ds_dir).problems
    uid = first["id"]
    assert f"{uid}: n_frames, sync_offset_s differ from the manifest" in problems
    assert any(p.startswith(f"{uid}: ema float32") for p in problems)
    first["n_frames"] -= 1
    first["sync"]["offset_s"] = offset
    first["split"] = "test"
    (ds_dir / "manifest.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    problems = check_hf(ds_dir).problems
    assert "split train does not hold the manifest's train ids in id order" in problems
    assert check_hf(exported["corpus"]).problems[0].startswith("Directory")


@settings(max_examples=40, deadline=None)
@given(lengths=st.lists(st.integers(0, 6), min_size=1, max_size=4),
       dims=st.sampled_from([(), (1, 3), (4, 3), (7,)]), seed=st.integers(0, 2**32 - 1))  # fmt: skip
def test_arrays_go_into_arrow_unchanged(lengths: list[int], dims: tuple[int, ...], seed: int) -> None:
    from emacap.export.hf import _lists

    rng = np.random.default_rng(seed)
    arrays = [rng.standard_normal((n, *dims)).astype(np.float32) for n in lengths]
    arrays[0][:1] = np.nan  # untracked frames stay NaN
    if dims == (4, 3):  # the EMA column's own type: load back through datasets
        feature = datasets.Array3D(shape=(None, 4, 3), dtype="float32")
        schema = datasets.Features({"ema": feature}).arrow_schema
        column = pa.ExtensionArray.from_storage(schema.field("ema").type, _lists(arrays))
        back = datasets.Dataset(pa.Table.from_arrays([column], schema=schema)).with_format("numpy")
        got = [back[i]["ema"].reshape(n, *dims) for i, n in enumerate(lengths)]
    else:
        got = [np.asarray(v, np.float32).reshape(n, *dims)
               for v, n in zip(_lists(arrays).to_pylist(), lengths, strict=True)]  # fmt: skip
    for a, b in zip(arrays, got, strict=True):
        assert b.shape == a.shape and np.array_equal(a, b, equal_nan=True)
