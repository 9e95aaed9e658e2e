"""Export: training corpora (``docs/corpus-format.md``).

:func:`export_corpus` writes one, :class:`Corpus` reads it back (with training
windows), :func:`check_corpus` verifies it (with a ridge probe of the
audio-EMA alignment).
"""

from .check import CheckReport, check_corpus
from .corpus import (
    MEDINA2022_LANDMARKS,
    ExportFrameWarning,
    ExportReport,
    ExportSettings,
    export_corpus,
)
from .loader import Corpus
from .sources import Utterance, list_utterances

__all__ = [
    "MEDINA2022_LANDMARKS",
    "CheckReport",
    "Corpus",
    "ExportFrameWarning",
    "ExportReport",
    "ExportSettings",
    "Utterance",
    "check_corpus",
    "export_corpus",
    "list_utterances",
]
