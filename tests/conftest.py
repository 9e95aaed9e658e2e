"""Shared fixtures. Test data lives in tests/data (see its README for sources)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
from hypothesis import settings

# CI runs the same examples every time (HYPOTHESIS_PROFILE=ci, set by .ci/run);
# local runs stay random and remember their failures in .hypothesis/.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev", print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

# liblsl reads its config once, when first used, by whichever test comes first:
# keep every LSL stream of the suite on this machine.
if "LSLAPICFG" not in os.environ:
    _lsl_cfg = Path(tempfile.mkdtemp(prefix="emacap-lsl-")) / "lsl_api.cfg"
    _lsl_cfg.write_text("[ports]\nIPv6 = disable\n[multicast]\nResolveScope = machine\n")
    os.environ["LSLAPICFG"] = str(_lsl_cfg)

DATA = Path(__file__).parent / "data"


@pytest.fixture
def data_dir() -> Path:
    return DATA


@pytest.fixture
def medina_layout():
    from emacap.model import SensorLayout

    return SensorLayout.builtin("medina2022")
