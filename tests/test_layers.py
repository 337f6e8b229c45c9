"""Imports point down the layers: base -> vlad -> discriminators -> translate -> retrieve -> cli, demo.

The discriminators' dense RootSIFT view (``S``) reads the torch dense SIFT of ``nightday.vlad``, by a
function-local import: importing ``nightday.discriminators`` still loads nothing of ``nightday.vlad``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "nightday"
BASE = {"errors", "io", "_nn", "_preprocess", "_deprecation", "_cache", "_progress", "_distributed", "_pool",
        "_checks"}
ALLOWED = {
    "base": BASE,
    "vlad": BASE | {"vlad"},
    "discriminators": BASE | {"discriminators", "vlad"},
    "translate": BASE | {"translate", "discriminators", "vlad"},
    "retrieve": BASE | {"retrieve", "translate", "vlad"},
}


def _layer(path: Path) -> str | None:
    part = path.relative_to(SRC).parts[0].removesuffix(".py")
    if part in BASE:
        return "base"
    return part if part in ALLOWED else None  # cli, demo, __init__: the top may import anything


def _imported_layers(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):  # function-local imports too
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
        for name in names:
            if name.startswith("nightday."):
                found.add(name.split(".")[1])
    return found


def test_no_module_imports_upwards() -> None:
    wrong = []
    for path in sorted(SRC.rglob("*.py")):
        layer = _layer(path)
        if layer is None:
            continue
        for target in _imported_layers(path) - ALLOWED[layer]:
            wrong.append(f"{path.relative_to(SRC)} imports nightday.{target}")
    assert not wrong, wrong


@pytest.mark.parametrize(("module", "forbidden"), [
    ("nightday.discriminators", ("nightday.translate", "nightday.retrieve", "nightday.vlad")),
    ("nightday.vlad", ("nightday.translate", "nightday.retrieve", "nightday.discriminators", "torch")),
    ("nightday.translate", ("nightday.retrieve",)),
    ("nightday", ("torch", "cv2", "nightday.vlad")),
])
def test_importing_a_module_loads_nothing_above_it(module: str, forbidden: tuple[str, ...]) -> None:
    code = f"import sys, {module}; print(' '.join(sorted(sys.modules)))"
    loaded = set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split())
    assert not loaded & set(forbidden), sorted(loaded & set(forbidden))
