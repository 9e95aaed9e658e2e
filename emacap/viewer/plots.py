"""Static figures (PNG) of trials, sync fits and sensor QA, for operators and researchers.

Each ``*_figure`` function returns a matplotlib :class:`~matplotlib.figure.Figure`
built with the object-oriented API on the Agg canvas (no pyplot, no display
needed); :func:`save_png` writes it atomically. ``emacap plot`` is the command
line; ``docs/plots.md`` shows what each figure looks like.

* :func:`trial_figure` — audio, spectrogram, per-sensor x/z over time, midsagittal view;
* :func:`sync_figure` — pulse-fit residuals, clock drift, one edge up close;
* :func:`qa_figure` — dropout and rms per sensor, reference rigidity over time.
"""

from __future__ import annotations

from ._figure import DEFAULT_DPI, DEFAULT_SIZE_IN, check_dpi, check_png_path, save_png
from .plot_qa import qa_figure, reference_distances
from .plot_sync import sync_figure
from .plot_trial import default_sensors, resolve_sensors, trial_figure

__all__ = [
    "DEFAULT_DPI",
    "DEFAULT_SIZE_IN",
    "check_dpi",
    "check_png_path",
    "default_sensors",
    "qa_figure",
    "reference_distances",
    "resolve_sensors",
    "save_png",
    "sync_figure",
    "trial_figure",
]
