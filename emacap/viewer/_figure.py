"""Plumbing shared by the static figures: style, figure creation, atomic PNG output.

Figures are built with matplotlib's object-oriented API (``Figure`` +
``FigureCanvasAgg``): no pyplot, no global backend, nothing drawn on a screen,
so the same code runs on a headless lab server and in the tests.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Union, cast

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

from ..atomic import atomic_output
from ..errors import UsageError
from .decimate import LINE_POINTS, decimate_line, envelope  # noqa: F401  (re-exported)

PathLike = Union[str, "os.PathLike[str]"]

#: Inches; 1280 × 800 pixels at :data:`DEFAULT_DPI`, which fits a laptop screen.
DEFAULT_SIZE_IN = (12.8, 8.0)
DEFAULT_DPI = 100
#: Below this a 12.8-inch figure's 9-point labels blur; above it one PNG gets huge.
DPI_RANGE = (40, 400)

#: Readable at 100 dpi on a laptop: nothing below 9 points.
STYLE: dict[str, Any] = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 9,
    "figure.titlesize": 13,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.framealpha": 0.85,
}

#: Colours of the problem markers, the same in every figure.
DROPOUT_COLOR = "#d62728"
THRESHOLD_COLOR = "#d62728"
OK_COLOR = "#4c72b0"


@contextmanager
def style() -> Iterator[None]:
    """Apply :data:`STYLE` while a figure is built (matplotlib reads it when artists are made)."""
    with matplotlib.rc_context(cast(Any, STYLE)):  # matplotlib types rc keys as Literals
        yield


def new_figure(size_in: tuple[float, float] = DEFAULT_SIZE_IN) -> Figure:
    """An Agg-backed figure with constrained layout; call inside :func:`style`."""
    fig = Figure(figsize=size_in, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def note(ax: Axes, text: str) -> None:
    """Centre a grey message in an axes that has nothing to show (and drop its ticks)."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.grid(False)
    ax.set_frame_on(False)


def text_block(ax: Axes, lines: list[str], *, monospace: bool = False) -> None:
    """Lines of text from the top left of an axes used as a text panel (no frame, no ticks)."""
    ax.axis("off")
    ax.text(
        0.0,
        1.0,
        "\n".join(lines),
        transform=ax.transAxes,
        va="top",
        ha="left",
        family="monospace" if monospace else None,
        fontsize=9,
        linespacing=1.5,
    )


def shade_spans(ax: Axes, starts: np.ndarray, ends: np.ndarray, **kw: Any) -> None:
    """Shade the full height of ``ax`` over ``[starts[i], ends[i]]`` (data x units).

    One collection however many spans there are, so a sensor that drops out a
    thousand times costs no more than one that drops out once; it does not
    change the axes' data limits.
    """
    if len(starts) == 0:
        return
    x0, x1 = np.asarray(starts, np.float64), np.asarray(ends, np.float64)
    verts = np.stack(
        [np.column_stack([x0, np.zeros_like(x0)]), np.column_stack([x0, np.ones_like(x0)]),
         np.column_stack([x1, np.ones_like(x1)]), np.column_stack([x1, np.zeros_like(x1)])],
        axis=1,
    )  # fmt: skip
    coll = PolyCollection(list(verts), transform=ax.get_xaxis_transform(), lw=0, **kw)
    ax.add_collection(coll, autolim=False)


def shade_where(ax: Axes, t: np.ndarray, mask: np.ndarray, **kw: Any) -> None:
    """Shade the runs of samples ``t`` where ``mask`` is true.

    Each run covers its samples' slots (half a sample period either side), so
    a single lost frame still shows.
    """
    m = np.asarray(mask, bool)
    if not m.any():
        return
    half = 0.5 * float(np.median(np.diff(t))) if len(t) > 1 else 0.5
    step = np.diff(np.concatenate([[0], m.view(np.int8), [0]]))
    first, last = np.flatnonzero(step == 1), np.flatnonzero(step == -1) - 1
    shade_spans(ax, t[first] - half, t[last] + half, **kw)


def check_dpi(dpi: int) -> int:
    """``dpi`` if it lies in :data:`DPI_RANGE`, else a :class:`UsageError` naming ``--dpi``."""
    lo, hi = DPI_RANGE
    if not lo <= dpi <= hi:
        raise UsageError(f"--dpi {dpi}: must be {lo}..{hi}")
    return dpi


def check_png_path(path: PathLike) -> Path:
    """The output path, checked before any work is done.

    Raises
    ------
    UsageError
        Not a ``.png`` name, or its folder does not exist (names ``-o``).
    """
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise UsageError(f"-o {p}: the output is a PNG image; name it *.png")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise UsageError(f"-o {p}: folder {folder} does not exist")
    if p.is_dir():
        raise UsageError(f"-o {p}: is a folder")
    return p


def render_rgb(fig: Figure, dpi: int = DEFAULT_DPI) -> np.ndarray:
    """Draw ``fig`` at ``dpi`` on its Agg canvas.

    One draw pass computes the constrained layout and paints; for a fresh
    figure the pixels are those ``savefig`` writes, which paints twice (a dry
    run for the layout, then the image). The figure's own dpi is left as it was.

    Returns
    -------
    (h, w, 3) uint8
        The image, ``w × h ≈ figsize × dpi`` pixels (truncated, as Agg does).
    """
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    old = fig.dpi
    try:
        fig.set_dpi(dpi)
        with style():
            canvas.draw()
        return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
    finally:
        fig.set_dpi(old)


def save_png(fig: Figure, path: PathLike, dpi: int = DEFAULT_DPI) -> Path:
    """Write ``fig`` as a PNG atomically: a reader never sees half an image.

    The image is stored with a palette of at most 256 colours (median cut, no
    dithering): a line plot has fewer distinct colours than that apart from
    anti-aliasing shades, and the file is 3–4 times smaller than true colour
    (a full trial figure ~125 kB instead of ~380 kB), small enough to mail or
    commit.

    Parameters
    ----------
    fig : Figure
    path : path-like
        Output ``*.png``; its folder must exist.
    dpi : int
        Pixels per inch; the image is ``figsize × dpi`` pixels.

    Returns
    -------
    Path
        The written file.
    """
    from PIL import Image, PngImagePlugin  # matplotlib depends on Pillow

    p = check_png_path(path)
    check_dpi(dpi)
    img = Image.fromarray(render_rgb(fig, dpi)).quantize(
        256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE
    )
    info = PngImagePlugin.PngInfo()
    info.add_text("Software", "emacap")
    with atomic_output(p) as f:
        img.save(f, format="PNG", optimize=True, pnginfo=info, dpi=(dpi, dpi))
    return p
