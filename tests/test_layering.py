"""The package layout keeps data flowing one way: nothing imports upward.

devices → sync → calibration → acquisition → export, on a foundation of
errors, the data model, protocols (wire codecs) and formats (files, used by
all). The simulators and the viewer sit beside the chain; cli and api sit on top.
The rule is checked on the source, import by import (lazy ones inside functions
too), so a violation names its file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).parent.parent / "emacap"

#: Each layer may import the layers before it, never one after it.
CHAIN = [
    "errors", "atomic", "lazy_scipy", "clock_model", "recording_info", "sensors", "model", "kinematics", "gaps", "protocols", "formats",
    "devices", "sync", "calibration", "acquisition", "export",
]  # fmt: skip
#: Beside the chain: what each may import besides the foundation and the chain.
BESIDE = {
    "simulators": set(CHAIN),  # a software articulograph serves over the real transports
    "viewer": set(CHAIN) | {"simulators"},
}
#: Exceptions, each with its reason.
ALLOWED = {
    ("devices", "simulators"): "the sim:// backend runs the simulator in process (lazily)",
}
TOP = {"cli", "api", "__init__", "__main__"}


def _layer(path: Path) -> str:
    rel = path.relative_to(PACKAGE).parts
    return rel[0] if len(rel) > 1 else rel[0].removesuffix(".py")


def _imports(path: Path) -> list[tuple[str, int]]:
    """(imported top-level emacap layer, line) for every import in ``path``."""
    rel = path.relative_to(PACKAGE).parts
    out = []
    for node in ast.walk(ast.parse(path.read_text("utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name.split(".")[1], node.lineno) for a in node.names
                    if a.name.startswith("emacap.")]  # fmt: skip
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                if node.module and node.module.startswith("emacap."):
                    out.append((node.module.split(".")[1], node.lineno))
                continue
            base = list(rel[:-1])[: len(rel) - node.level]
            parts = base + [p for p in (node.module or "").split(".") if p]
            if parts:
                out.append((parts[0].removesuffix(".py"), node.lineno))
            else:  # "from . import x" at the package root
                out += [(a.name, node.lineno) for a in node.names]
    return out


def _allowed(src: str, dst: str) -> bool:
    if src == dst or src in TOP or dst == "__version__":
        return True
    if dst in TOP:
        return False
    if (src, dst) in ALLOWED:
        return True
    if src in BESIDE:
        return dst in BESIDE[src]
    if dst in BESIDE:
        return False
    if src in CHAIN and dst in CHAIN:
        return CHAIN.index(dst) < CHAIN.index(src)
    return False


def test_every_module_is_in_a_known_layer() -> None:
    known = set(CHAIN) | set(BESIDE) | TOP
    unknown = {_layer(p) for p in PACKAGE.rglob("*.py")} - known
    assert not unknown, f"add {sorted(unknown)} to the layering rule"


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_upward_import(path: Path) -> None:
    src = _layer(path)
    bad = [f"{path.relative_to(PACKAGE.parent)}:{line} imports emacap.{dst}"
           for dst, line in _imports(path) if not _allowed(src, dst)]  # fmt: skip
    assert not bad, "\n".join(bad)
