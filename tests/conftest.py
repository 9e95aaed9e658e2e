"""Shared fixtures. Test data lives in tests/data (see its README for sources)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

DATA = Path(__file__).parent / "data"


@pytest.fixture
def data_dir() -> Path:
    return DATA


@pytest.fixture
def medina_layout():
    from emacap.model import SensorLayout

    return SensorLayout.builtin("medina2022")
