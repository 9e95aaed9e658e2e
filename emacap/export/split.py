"""Train/test splits without leakage: whole groups go to one split.

``group_by="text"`` groups every repetition of a prompt (normal and fast rate,
other sessions) by its normalized text (:func:`normalize_text`); an utterance
without text is a group of its own. ``trial`` makes every utterance a group,
``subject`` every speaker.
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import UsageError

__all__ = ["GROUP_BY", "normalize_text", "group_key", "assign_splits"]

GROUP_BY: tuple[str, ...] = ("text", "trial", "subject")


def normalize_text(text: str) -> str:
    """Case-folded, punctuation removed, whitespace collapsed (Unicode NFKC first).

    ``"The birch canoe  slid."`` and ``"the birch canoe slid"`` are the same prompt.
    """
    t = unicodedata.normalize("NFKC", text).casefold()
    t = "".join(" " if unicodedata.category(c).startswith("P") else c for c in t)
    return re.sub(r"\s+", " ", t).strip()


def group_key(entry: Mapping[str, Any], group_by: str) -> str:
    """The group of a manifest entry (``id``, ``text``, ``subject``)."""
    if group_by not in GROUP_BY:
        raise UsageError(f"group_by: {group_by!r}: choose one of {', '.join(GROUP_BY)}")
    if group_by == "subject":
        return "subject:" + str(entry["subject"])
    text = normalize_text(entry.get("text") or "") if group_by == "text" else ""
    return "text:" + text if text else "id:" + str(entry["id"])


def assign_splits(
    entries: Sequence[Mapping[str, Any]], train_fraction: float, seed: int, group_by: str
) -> dict[str, str]:
    """``{id: "train" | "test"}``, grouped by ``group_by``.

    The groups, sorted, are shuffled with ``numpy.random.default_rng(seed)``;
    groups go to train in that order while train holds fewer than
    ``train_fraction`` of the utterances, the rest to test. With two or more
    groups and ``0 < train_fraction < 1`` both splits get at least one group.
    """
    if not 0.0 <= train_fraction <= 1.0:
        raise UsageError(f"train_fraction: {train_fraction:g} is not within 0..1")
    groups: dict[str, list[str]] = {}
    for e in entries:
        groups.setdefault(group_key(e, group_by), []).append(str(e["id"]))
    names = sorted(groups)
    order = np.random.default_rng(seed).permutation(len(names))
    target = train_fraction * len(entries)
    split: dict[str, str] = {}
    n_train = 0
    for g in order:
        split[names[g]] = "train" if n_train < target else "test"
        n_train += len(groups[names[g]]) if split[names[g]] == "train" else 0
    if 0 < train_fraction < 1 and len(names) > 1 and "test" not in split.values():
        split[names[order[-1]]] = "test"
    return {i: split[g] for g in names for i in groups[g]}
