"""A BIDS dataset of motion recordings: checked by the official validator, and read.

:func:`read_bids` reads every recording of a dataset after checking it
(:func:`check_dataset`): with the official ``bids-validator`` (npm) when it is
installed (:func:`find_validator`: ``EMACAP_BIDS_VALIDATOR``, or the cache folder
``scripts/bids-validator.sh`` installs it into), else with emacap's own checks of
the dataset description, the file names and the folders. One recording's files
are :mod:`~emacap.formats.bids`'s.
"""

from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any, Union

from ..errors import FormatError, UsageError
from ..model import Recording
from .bids import MOTION_SUFFIX, BidsName, read_motion
from .sidecar import read_json

__all__ = [
    "VALIDATOR_VERSION",
    "ValidatorIssue",
    "ValidatorResult",
    "check_dataset",
    "find_validator",
    "read_bids",
    "run_validator",
]

PathLike = Union[str, "os.PathLike[str]"]

#: The ``bids-validator`` npm version ``scripts/bids-validator.sh`` installs.
VALIDATOR_VERSION = "1.15.0"

@dataclass(frozen=True)
class ValidatorIssue:
    """One error or warning of the validator: its ``key``, ``reason`` and the files
    (dataset-relative) with their evidence."""

    key: str
    reason: str
    files: tuple[str, ...] = ()

    def one_line(self) -> str:
        where = f" ({'; '.join(self.files[:3])}{' …' if len(self.files) > 3 else ''})" if self.files else ""
        return f"{self.key}: {self.reason}{where}"


@dataclass(frozen=True)
class ValidatorResult:
    """The validator's verdict on a dataset."""

    errors: tuple[ValidatorIssue, ...]
    warnings: tuple[ValidatorIssue, ...]
    version: str

    @property
    def ok(self) -> bool:
        return not self.errors


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "emacap" / "bids-validator" / VALIDATOR_VERSION


def find_validator() -> Path | None:
    """The ``bids-validator`` executable: ``$EMACAP_BIDS_VALIDATOR`` if set, else the one
    ``scripts/bids-validator.sh`` installs
    (``${XDG_CACHE_HOME:-~/.cache}/emacap/bids-validator/VERSION/``); None when absent."""
    env = os.environ.get("EMACAP_BIDS_VALIDATOR")
    candidate = Path(env) if env else _cache_dir() / "node_modules" / ".bin" / "bids-validator"
    return candidate if candidate.is_file() and os.access(candidate, os.X_OK) else None


def run_validator(root: PathLike, *, validator: PathLike | None = None,
                  timeout_s: float = 300.0) -> ValidatorResult:  # fmt: skip
    """Run the official ``bids-validator`` on the dataset ``root`` (``--json``).

    Raises
    ------
    UsageError
        The validator is not installed (naming ``validator``; ``make test`` and
        ``scripts/bids-validator.sh`` install it), or gives no JSON.
    """
    exe = Path(validator) if validator is not None else find_validator()
    if exe is None or not exe.is_file():
        raise UsageError("validator: bids-validator is not installed (run "
                         "scripts/bids-validator.sh, or set EMACAP_BIDS_VALIDATOR)")
    try:
        done = subprocess.run([os.fspath(exe), os.fspath(root), "--json", "--no-color"],
                              capture_output=True, text=True, timeout=timeout_s, check=False)  # fmt: skip
    except (OSError, subprocess.TimeoutExpired) as e:
        raise UsageError(f"validator: {exe} did not run: {e}") from None
    try:
        report = json.loads(done.stdout)
        issues = report["issues"]
    except (ValueError, KeyError, TypeError):
        last = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise UsageError(f"validator: {exe} gave no JSON report ({last[0]})") from None

    def parse(items: Any) -> tuple[ValidatorIssue, ...]:
        return tuple(ValidatorIssue(str(i.get("key")), str(i.get("reason", "")).split(". ")[0].rstrip("."),
                                    tuple(dict.fromkeys(_where(f) for f in i.get("files") or [] if
                                                        isinstance(f, dict) and f.get("file"))))
                     for i in items or [] if isinstance(i, dict))  # fmt: skip

    return ValidatorResult(parse(issues.get("errors")), parse(issues.get("warnings")),
                           VALIDATOR_VERSION)  # fmt: skip


def _where(f: dict[str, Any]) -> str:
    """``/sub-01/…_motion.json: line 3: <evidence>`` of one file of a validator issue."""
    parts = [str((f.get("file") or {}).get("relativePath") or "")]
    if f.get("line"):
        parts.append(f"line {f['line']}")
    evidence = " ".join(str(f.get("evidence") or "").split())
    if evidence and evidence != PurePath(parts[0]).name:
        parts.append(evidence[:80] + (" …" if len(evidence) > 80 else ""))
    return ": ".join(parts)


def _own_checks(root: Path) -> list[Path]:
    """emacap's checks of a dataset without the validator; its motion.tsv files."""
    desc = root / "dataset_description.json"
    if not desc.is_file():
        raise FormatError("not a BIDS dataset: no dataset_description.json", root)
    d = read_json(desc)
    if not isinstance(d, dict) or not isinstance(d.get("Name"), str) or \
            not isinstance(d.get("BIDSVersion"), str):
        raise FormatError("needs Name and BIDSVersion", desc)
    found = sorted(root.glob("sub-*/motion/*" + MOTION_SUFFIX)) + \
        sorted(root.glob("sub-*/ses-*/motion/*" + MOTION_SUFFIX))
    if not found:
        raise FormatError("no sub-*/[ses-*/]motion/*_motion.tsv", root)
    for f in found:
        try:
            name = BidsName.parse(f.name)
        except UsageError as e:
            raise FormatError(str(e).removeprefix("path: "), f) from None
        if PurePath(*f.relative_to(root).parts[:-1]) != name.folder:
            raise FormatError(f"in the wrong folder (its entities say {name.folder})", f)
    return found


def check_dataset(root: PathLike, *, validator: PathLike | None = None) -> ValidatorResult | None:
    """Check the BIDS dataset ``root``: by the official validator when installed
    (``validator``, else :func:`find_validator`), else by emacap's own checks
    (dataset_description.json, file names and folders; each recording's sidecars as
    it is read). Returns the validator's result, None without it.

    Raises
    ------
    FormatError
        In one line: the validator's first error (and how many more), or emacap's
        own reason, naming the file.
    """
    r = Path(root)
    if not r.is_dir():
        raise FormatError("not a folder", r)
    exe = Path(validator) if validator is not None else find_validator()
    result = None
    if exe is not None:
        result = run_validator(r, validator=exe)
        if result.errors:
            more = f" (and {len(result.errors) - 1} more errors)" if len(result.errors) > 1 else ""
            raise FormatError(f"bids-validator: {result.errors[0].one_line()}{more}", r)
    _own_checks(r)
    return result


def read_bids(root: PathLike, *, validate: bool = True,
              validator: PathLike | None = None) -> list[tuple[BidsName, Recording]]:  # fmt: skip
    """Every motion recording of the BIDS dataset ``root``, in path order, after
    :func:`check_dataset` (unless ``validate`` is false)."""
    r = Path(root)
    if validate:
        check_dataset(r, validator=validator)
    return [(BidsName.parse(f.name), read_motion(f)) for f in _own_checks(r)]
