"""Hugging Face ``datasets`` export: :func:`export_hf`, :func:`corpus_to_hf` (``docs/hf.md``).

A corpus (``docs/corpus-format.md``) becomes a ``DatasetDict`` with its ``train``
and ``test`` splits, written by ``save_to_disk`` and read back by
``datasets.load_from_disk``: one row per utterance with its audio, its EMA
array and the manifest's scalar fields. ``corpus.json``, ``stats.json`` and
``manifest.jsonl`` are copied beside the splits, so nothing of the corpus is lost.

The rows go into Arrow files :data:`WRITER_BATCH` utterances at a time, through
pyarrow's stream writer, with the datasets features' own Arrow schema; the
splits are then opened with ``Dataset.from_file`` and saved. Memory does not
grow with the corpus. (``Dataset.from_generator`` does the same, but its writer
turns every audio sample into a Python float: 16 times slower, measured in
``docs/hf.md``.) The dataset is built in a temporary folder beside ``out`` and
renamed into place when it is complete. ``datasets`` (with pyarrow) is an
optional extra (``pip install 'emacap[hf]'``), imported only here, on first
call; nothing here reaches the network.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from itertools import islice
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .. import __version__
from ..errors import EmaError, UsageError
from .check import CheckReport, check_stats
from .corpus import ExportReport, ExportSettings, export_corpus
from .loader import Corpus
from .moments import Moments
from .staging import staged as _work_dir
from .staging import swap_in

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = ["COLUMNS", "HF_FILES", "STRINGS", "WRITER_BATCH", "Progress", "check_hf", "corpus_to_hf",
           "export_hf"]

#: ``progress(items, total)``: wraps an iterator (a progress bar), yielding the same items.
Progress = Callable[[Iterable[Any], int], Iterable[Any]]
#: The first columns: the manifest's strings that name an utterance.
STRINGS = ("id", "text", "subject", "session", "trial")
#: The manifest's scalar fields as columns, after :data:`STRINGS`, ``audio`` and
#: ``ema``: column, path in a manifest entry, ``datasets`` value type.
COLUMNS: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("n_frames", ("n_frames",), "int32"),
    ("n_audio", ("n_audio",), "int64"),
    ("duration_s", ("duration_s",), "float64"),
    ("rate", ("rate",), "string"),
    ("source", ("source",), "string"),
    ("audio_start_s", ("audio_start_s",), "float64"),
    ("sync_assumed", ("sync", "assumed"), "bool"),
    ("sync_method", ("sync", "method"), "string"),
    ("sync_offset_s", ("sync", "offset_s"), "float64"),
    ("sync_drift_ppm", ("sync", "drift_ppm"), "float64"),
    ("sync_segments", ("sync", "segments"), "int32"),
    ("sync_note", ("sync", "note"), "string"),
    ("qa_nan_frames", ("qa", "nan_frames"), "int32"),
    ("qa_corrected_fraction", ("qa", "corrected_fraction"), "float64"),
    ("qa_head_invalid_cause", ("qa", "head_invalid_cause"), "string"),
)
#: The corpus files copied beside the splits.
HF_FILES = ("corpus.json", "stats.json", "manifest.jsonl")
#: Utterances per Arrow record batch: what is held in memory at a time.
WRITER_BATCH = 16


def _datasets() -> Any:
    try:
        import datasets
        import pyarrow  # noqa: F401  (datasets' own dependency, used here directly)
    except ImportError:
        raise UsageError("format: hf needs the Hugging Face datasets package, an optional "
                         "extra: pip install 'emacap[hf]'") from None  # fmt: skip
    return datasets


def export_hf(
    sources: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    settings: ExportSettings | None = None,
    *,
    force: bool = False,
    workers: int | None = None,
    progress: Progress | None = None,
    scheduler: object | None = None,
    layout: str | None = None,
) -> ExportReport:
    """Export ``sources`` as a Hugging Face dataset in ``out``.

    The corpus is exported by :func:`~emacap.export.export_corpus` (the same
    utterances, splits and statistics) into a temporary folder beside ``out``,
    converted by :func:`corpus_to_hf`, and removed.

    Parameters
    ----------
    sources, settings, workers, layout
        As for :func:`~emacap.export.export_corpus` (``settings.textgrid`` is
        refused: a dataset has no place for the TextGrids).
    out : path
        The dataset folder: new, empty, or (with ``force``) a dataset to replace.
    force : bool
        Replace a folder that holds a saved dataset.
    progress : callable, optional
        ``progress(items, total)`` wraps the export's and then the conversion's
        iterator (progress bars).
    scheduler : str or dask.distributed.Client, optional
        Export the corpus on this Dask cluster (``export_corpus(scheduler=)``).

    Returns
    -------
    ExportReport
        The corpus export's report, with ``out`` the dataset folder.

    Raises
    ------
    UsageError
        ``datasets`` is not installed, ``settings.textgrid`` is set, ``out`` is
        not empty and not a dataset (or a dataset, without ``force``), or as
        :func:`~emacap.export.export_corpus` raises.
    """
    s = settings or ExportSettings()
    if s.textgrid:
        raise UsageError("textgrid: a Hugging Face dataset holds no TextGrids; export a "
                         "corpus for them")  # fmt: skip
    _datasets()
    dest = Path(out)
    _check_out(dest, force)
    with _work_dir(dest) as work:
        report = export_corpus(sources, work / "corpus", s, workers=workers, progress=progress,
                               scheduler=scheduler, layout=layout)  # fmt: skip
        corpus_to_hf(work / "corpus", dest, force=force, progress=progress)
    return replace(report, out=str(dest))


def corpus_to_hf(
    corpus: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> ExportReport:
    """Convert the corpus folder ``corpus`` into a Hugging Face dataset in ``out``.

    ``out`` holds ``dataset_dict.json`` with ``train/`` and ``test/`` (as
    ``DatasetDict.save_to_disk`` writes them) and the corpus's ``corpus.json``,
    ``stats.json`` and ``manifest.jsonl``. Columns: ``id``, ``text``, ``subject``,
    ``session``, ``trial`` (strings), ``audio`` (``{"array": float32 (n_audio,),
    full scale ±1, "sampling_rate": Hz}``, the corpus wav's samples), ``ema``
    (float32 ``(n_frames, L, 3)`` mm in the corpus frame, or ``(n_frames, 3 L)``
    for a ``flat`` corpus: the ``.npy`` as stored) and :data:`COLUMNS`.
    ``DatasetInfo.description`` describes the corpus in a few lines; its last
    line is JSON with the settings, landmarks, units, frame and train mean/std.

    Parameters
    ----------
    corpus : path
        A corpus written by :func:`~emacap.export.export_corpus`.
    out : path
        The dataset folder: new, empty, or (with ``force``) a dataset to replace.
    force : bool
        Replace a folder that holds a saved dataset.
    progress : callable, optional
        ``progress(ids, total)`` wraps the iterator of utterance ids as they are converted.

    Returns
    -------
    ExportReport
        The corpus's counts, skipped utterances and notes, with ``out`` the dataset folder.

    Raises
    ------
    UsageError
        ``datasets`` is not installed, or ``out`` is not empty and not a dataset
        (or a dataset, without ``force``).
    FormatError
        ``corpus`` is not a corpus.
    """
    ds = _datasets()
    c = Corpus(corpus)
    dest = Path(out)
    _check_out(dest, force)
    features = _features(ds, c)
    description = _description(c)
    splits = {name: c.ids(name) for name in ("train", "test")}
    ids = splits["train"] + splits["test"]
    order = iter(progress(ids, len(ids)) if progress else ids)
    rate = int(c.info["audio"]["rate_hz"])

    import pyarrow as pa

    schema = features.arrow_schema
    with _work_dir(dest) as work, _quiet(ds):
        built = ds.DatasetDict()
        for name, split_ids in splits.items():
            path = str(work / f"{name}.arrow")
            with pa.OSFile(path, "wb") as sink, pa.ipc.new_stream(sink, schema) as writer:
                for start in range(0, len(split_ids), WRITER_BATCH):
                    batch = islice(order, min(WRITER_BATCH, len(split_ids) - start))
                    writer.write_table(_table([_row(c, uid, rate) for uid in batch], schema))
            built[name] = ds.Dataset.from_file(
                path, info=ds.DatasetInfo(description=description, features=features), split=name)
        next(order, None)  # the last id is out: the bar ends
        staged = work / "dataset"
        # (a split without rows is saved without a data file unless given one shard,
        # and then does not load)
        built.save_to_disk(str(staged), num_shards={n: 1 for n, i in splits.items() if not i})
        del built
        for name in HF_FILES:
            shutil.copyfile(c.path / name, staged / name)
        swap_in(staged, dest, work)
    return _report(c, dest)


def _row(c: Corpus, uid: str, rate: int) -> dict[str, Any]:
    return {**_row_scalars(c.entry(uid)),
            "audio": {"array": c.audio(uid), "sampling_rate": rate},
            "ema": np.load(c.path / "ema" / f"{uid}.npy", allow_pickle=False)}  # fmt: skip


def _row_scalars(e: dict[str, Any]) -> dict[str, Any]:
    """A manifest entry's values in the columns beside ``audio`` and ``ema``."""
    row: dict[str, Any] = {key: e.get(key) for key in STRINGS}
    for column, path, _ in COLUMNS:
        value: Any = e
        for k in path:
            value = value.get(k) if isinstance(value, dict) else None
        row[column] = value
    row["notes"] = list(e.get("notes") or [])
    return row


def _table(rows: list[dict[str, Any]], schema: pa.Schema) -> pa.Table:
    """``rows`` as Arrow columns of ``schema``; the audio and EMA arrays go in whole
    (datasets' own writer turns each sample into a Python float on the way)."""
    import pyarrow as pa

    columns = []
    for f in schema:
        values = [r[f.name] for r in rows]
        if f.name == "audio":
            columns.append(pa.StructArray.from_arrays(
                [_lists([v["array"] for v in values]),
                 pa.array([v["sampling_rate"] for v in values], pa.int32())],
                fields=list(f.type)))  # fmt: skip
        elif f.name == "ema":
            columns.append(pa.ExtensionArray.from_storage(f.type, _lists(values)))
        else:
            columns.append(pa.array(values, f.type))
    return pa.Table.from_arrays(columns, schema=schema)


def _lists(arrays: list[np.ndarray]) -> pa.Array:
    """Float32 arrays of shapes ``(n_i, *dims)`` as nested Arrow lists: one list of
    ``n_i`` per array, each element a list of lists of ``dims`` (no copy per element)."""
    import pyarrow as pa

    out: pa.Array = pa.array(np.concatenate([a.reshape(-1) for a in arrays]).astype(np.float32))
    for size in reversed(arrays[0].shape[1:]):
        out = pa.ListArray.from_arrays(pa.array(np.arange(len(out) // size + 1, dtype=np.int32)
                                                * size), out)  # fmt: skip
    offsets = np.concatenate([[0], np.cumsum([len(a) for a in arrays])]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), out)


def _features(ds: Any, c: Corpus) -> Any:
    shape = c.info["ema"]["shape"]  # ["n_frames", L, 3] or ["n_frames", 3 L]
    array = ds.Array3D if len(shape) == 3 else ds.Array2D
    string = ds.Value("string")
    return ds.Features({
        **{key: string for key in STRINGS},
        "audio": {"array": ds.Sequence(ds.Value("float32")), "sampling_rate": ds.Value("int32")},
        "ema": array(shape=(None, *shape[1:]), dtype="float32"),
        **{column: ds.Value(dtype) for column, _, dtype in COLUMNS},
        "notes": ds.Sequence(string),
    })  # fmt: skip


def _description(c: Corpus) -> str:
    info, stats = c.info, c.stats
    counts = info["counts"]
    text = (
        f"EMA corpus exported by emacap {__version__} ({counts['utterances']} utterances: "
        f"{counts['train']} train, {counts['test']} test).\n"
        f"audio: mono, {info['audio']['rate_hz']:g} Hz, float32 full scale ±1 "
        f"(the corpus wavs' {info['audio']['subtype']} samples).\n"
        f"ema: float32 ({', '.join(map(str, info['ema']['shape']))}), {info['units']}, "
        f"landmarks {', '.join(info['landmarks'])}, axes x, y, z; frame "
        f"{info['frame']['name']}: {info['frame']['description']}.\n"
        f"frames: {info['frame_rate_hz']:g} per second; {info['timing']}.\n"
        "corpus.json, stats.json and manifest.jsonl lie beside the splits; the next line "
        "holds the settings and the train statistics as JSON.\n"
    )
    record = {key: info[key] for key in ("settings", "landmarks", "units", "frame", "audio",
                                         "ema", "frame_rate_hz", "samples_per_frame")}  # fmt: skip
    record["stats"] = {key: stats[key] for key in ("split", "utterances", "frames", "count",
                                                   "mean", "std")}  # fmt: skip
    return text + json.dumps(record, ensure_ascii=False, allow_nan=False)


def check_hf(path: str | os.PathLike[str], *, allow_nan: bool = False) -> CheckReport:
    """Check a dataset written by :func:`corpus_to_hf` against the corpus files beside
    it; returns what is wrong (never raises for a bad dataset).

    Checked: it loads; the splits hold the manifest's ids of each split, in id
    order; each row's scalars equal its manifest entry; ``ema`` is float32 of
    the corpus's shape with ``n_frames`` frames, no NaN unless ``allow_nan``;
    ``audio`` holds ``n_frames × samples_per_frame`` samples at the corpus rate;
    ``stats.json`` is what the train rows give.
    """
    ds = _datasets()
    try:
        c = Corpus(path)
        dd = ds.load_from_disk(os.fspath(path))
    except (EmaError, OSError, ValueError) as err:  # (datasets: FileNotFoundError, ValueError)
        return CheckReport(os.fspath(path), 0, [str(err).splitlines()[0]])
    problems: list[str] = []
    L, spf, rate = len(c.landmarks), c.samples_per_frame, int(c.info["audio"]["rate_hz"])
    flat = c.info["settings"].get("ema_shape") == "flat"
    train = Moments.empty((L, 3))
    for name in ("train", "test"):
        if name not in dd or list(dd[name]["id"]) != c.ids(name):
            problems.append(f"split {name} does not hold the manifest's {name} ids in id order")
            continue
        for row in dd[name].with_format("numpy"):
            uid, e = str(row["id"]), c.entry(str(row["id"]))
            want = _row_scalars(e)
            differ = [k for k in want if _plain(row[k]) != want[k]]
            if differ:
                problems.append(f"{uid}: {', '.join(differ)} differ from the manifest")
            shape = (e["n_frames"], 3 * L) if flat else (e["n_frames"], L, 3)
            ema, audio = row["ema"], row["audio"]
            if ema.dtype != np.float32 or ema.shape != shape:
                problems.append(f"{uid}: ema {ema.dtype} {ema.shape}, expected float32 {shape}")
                continue
            x = ema.reshape(len(ema), L, 3)
            if not allow_nan and np.isnan(x).any():
                problems.append(f"{uid}: {int(np.isnan(x).any(axis=(1, 2)).sum())} frame(s) hold NaN")
            if len(audio["array"]) != e["n_frames"] * spf or int(audio["sampling_rate"]) != rate:
                problems.append(f"{uid}: audio holds {len(audio['array'])} samples at "
                                f"{int(audio['sampling_rate'])} Hz; expected "
                                f"{e['n_frames'] * spf} at {rate} Hz")  # fmt: skip
            if name == "train":
                train = train.merge(Moments.of(x))
    problems += check_stats(c.stats, train)
    return CheckReport(os.fspath(path), len(c.manifest), problems)


def _plain(value: Any) -> Any:
    """A numpy-format cell as the manifest's JSON value (numpy scalars and arrays as Python)."""
    return value.tolist() if isinstance(value, (np.ndarray, np.generic)) else value


def _report(c: Corpus, dest: Path) -> ExportReport:
    counts = c.info["counts"]
    notes = [{"id": e["id"], "note": n} for e in c.manifest for n in e.get("notes") or []]
    return ExportReport(str(dest), counts["utterances"], counts["train"], counts["test"],
                        counts["frames"], list(c.info.get("skipped", [])), notes)  # fmt: skip


def _check_out(dest: Path, force: bool) -> None:
    """Refuse a ``dest`` that holds anything but a dataset, and a dataset unless ``force``."""
    if dest.exists() and not dest.is_dir():
        raise UsageError(f"out: {dest} is a file, not a dataset folder")
    if not dest.is_dir() or not any(dest.iterdir()):
        return
    if not (dest / "dataset_dict.json").is_file():
        raise UsageError(f"out: {dest} is not empty and holds no saved dataset "
                         "(dataset_dict.json); choose a new or empty folder")  # fmt: skip
    if not force:
        raise UsageError(f"out: {dest} holds a dataset; force=True replaces it")


@contextmanager
def _quiet(ds: Any) -> Iterator[None]:
    """Without datasets' own progress bars (ours shows the conversion), restored after."""
    was_disabled = ds.utils.are_progress_bars_disabled()
    ds.utils.disable_progress_bars()
    try:
        yield
    finally:
        if not was_disabled:
            ds.utils.enable_progress_bars()
