"""The README's "Python API" snippets run as written, in order, in one namespace.

A snippet that drifts from the API fails here instead of in a new user's notebook.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

README = Path(__file__).parent.parent / "README.md"


def _api_snippets() -> list[str]:
    text = README.read_text("utf-8")
    m = re.search(r"^## Python API\n(.*?)(?=^## )", text, re.S | re.M)
    assert m, "README has no '## Python API' section"
    blocks = re.findall(r"^```python\n(.*?)^```", m.group(1), re.S | re.M)
    assert blocks, "the Python API section has no python code blocks"
    return blocks


def test_readme_python_api_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": "readme"}
    for i, code in enumerate(_api_snippets(), 1):
        try:
            exec(compile(code, f"README.md python block {i}", "exec"), namespace)
        except Exception as e:  # pragma: no cover - the message is the point
            pytest.fail(f"README python block {i} failed: {type(e).__name__}: {e}\n{code}")
    assert os.listdir(tmp_path), "the snippets wrote nothing"
