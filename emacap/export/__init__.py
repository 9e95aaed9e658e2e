"""Export: training corpora (``docs/corpus-format.md``).

:func:`export_corpus` writes one, :class:`Corpus` reads it back (with training
windows), :func:`check_corpus` verifies it (with a ridge probe of the
audio-EMA alignment). :func:`export_hf` writes the same utterances as a Hugging
Face dataset (``docs/hf.md``), :func:`export_bids` as a BIDS motion dataset
(``docs/bids.md``).
"""

from .bids import BidsReport, export_bids
from .check import CheckReport, check_corpus
from .corpus import (
    MEDINA2022_LANDMARKS,
    ExportFrameWarning,
    ExportReport,
    ExportSettings,
    export_corpus,
)
from .hf import check_hf, corpus_to_hf, export_hf
from .loader import Corpus
from .sources import Utterance, list_utterances

__all__ = [
    "MEDINA2022_LANDMARKS",
    "BidsReport",
    "CheckReport",
    "Corpus",
    "ExportFrameWarning",
    "ExportReport",
    "ExportSettings",
    "Utterance",
    "check_corpus",
    "check_hf",
    "corpus_to_hf",
    "export_bids",
    "export_corpus",
    "export_hf",
    "list_utterances",
]
