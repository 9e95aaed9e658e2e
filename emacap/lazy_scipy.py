"""scipy functions imported on first call, for modules that every command loads.

``import scipy.stats`` takes 0.5–1 s (it loads its distributions); sync and
calibration need only its ``median_abs_deviation``, and only when they run. A
module-level import made ``emacap --help`` take 1.5 s. ``import scipy.signal``
costs as much (it imports ``scipy.stats``): only resampling uses it, not
``emacap sync check``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["firwin", "median_abs_deviation", "resample_poly"]


def median_abs_deviation(
    x: Any, center: Callable[..., Any] | None = None, scale: float | str = 1.0, **kwargs: Any
) -> Any:
    """:func:`scipy.stats.median_abs_deviation`, same arguments and result.

    A finite, non-empty 1-d array with the default axis and NaN policy (every
    caller's case) is computed here, by scipy's own arithmetic, without importing
    ``scipy.stats``; anything else goes to scipy.
    """
    a = np.asarray(x)
    if kwargs or a.ndim != 1 or a.size == 0 or a.dtype.kind not in "fiu" or not np.isfinite(a).all():
        from scipy.stats import median_abs_deviation as mad

        return mad(x, center=center, scale=scale, **kwargs)
    if isinstance(scale, str):
        if scale.lower() != "normal":
            raise ValueError(f"{scale} is not a valid scale value.")
        scale = 0.6744897501960817  # scipy.special.ndtri(0.75), as scipy has it
    med = np.expand_dims((center or np.median)(a, axis=0), axis=0)
    return np.median(np.abs(a - med), axis=0) / scale


def firwin(*args: Any, **kwargs: Any) -> Any:
    """:func:`scipy.signal.firwin`, same arguments and result."""
    from scipy.signal import firwin as fir

    return fir(*args, **kwargs)


def resample_poly(*args: Any, **kwargs: Any) -> Any:
    """:func:`scipy.signal.resample_poly`, same arguments and result."""
    from scipy.signal import resample_poly as poly

    return poly(*args, **kwargs)
