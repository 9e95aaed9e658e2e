"""scipy functions imported on first call, for modules that every command loads.

``import scipy.stats`` takes 0.5–1 s (it loads its distributions); sync and
calibration need only its ``median_abs_deviation``, and only when they run. A
module-level import made ``emacap --help`` take 1.5 s.
"""

from __future__ import annotations

from typing import Any

__all__ = ["median_abs_deviation"]


def median_abs_deviation(x: Any, **kwargs: Any) -> Any:
    """:func:`scipy.stats.median_abs_deviation`, same arguments and result."""
    from scipy.stats import median_abs_deviation as mad

    return mad(x, **kwargs)
