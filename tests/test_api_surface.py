"""The public surface is pinned: removing or renaming a public name fails here.

To change the surface on purpose, update tests/api_surface.json in the same commit
(and keep the old name working through nightday._deprecation for a release).
"""

from __future__ import annotations

import importlib
import inspect
import json
from pathlib import Path

import pytest

SURFACE = Path(__file__).with_name("api_surface.json")
MODULES = ["nightday", "nightday.vlad", "nightday.translate", "nightday.discriminators", "nightday.retrieve",
           "nightday.errors", "nightday.io"]
# Entry points other code calls: their signatures are pinned too.
FIXED_SIGNATURES = [
    "nightday.vlad.DenseVLAD.encode",
    "nightday.vlad.DenseVLAD.encode_many",
    "nightday.translate.Translator.from_todaygan",
    "nightday.retrieve.Localizer.build",
    "nightday.retrieve.Localizer.localize",
    "nightday.translate.Trainer.fit",
]


def current_surface() -> dict[str, object]:
    names = {m: sorted(importlib.import_module(m).__all__) for m in MODULES}
    signatures = {}
    for dotted in FIXED_SIGNATURES:
        module, cls, attr = dotted.rsplit(".", 2)
        signatures[dotted] = str(inspect.signature(getattr(getattr(importlib.import_module(module), cls), attr)))
    return {"modules": names, "signatures": signatures}


def test_public_names_and_signatures_are_pinned() -> None:
    pinned = json.loads(SURFACE.read_text())
    now = current_surface()
    for module, names in pinned["modules"].items():
        missing = sorted(set(names) - set(now["modules"][module]))  # type: ignore[index]
        assert not missing, f"{module} lost public names {missing}: deprecate instead of removing"
    for dotted, signature in pinned["signatures"].items():
        assert now["signatures"][dotted] == signature, f"signature of {dotted} changed"  # type: ignore[index]


def test_every_public_name_resolves_and_is_documented() -> None:
    for module_name in MODULES:
        module = importlib.import_module(module_name)
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                assert obj.__doc__ and obj.__doc__.strip(), f"{module_name}.{name} has no docstring"


def test_import_nightday_is_light() -> None:
    import subprocess
    import sys

    code = "import sys, nightday; print(any(m in sys.modules for m in ('torch', 'cv2', 'faiss')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.parametrize("module", MODULES)
def test_all_is_sorted_set(module: str) -> None:
    names = importlib.import_module(module).__all__
    assert len(names) == len(set(names)), f"{module}.__all__ repeats a name"
    assert list(names) == sorted(names), f"{module}.__all__ is not sorted: {names}"


def test_every_public_callable_has_an_example() -> None:
    for module_name in MODULES:
        module = importlib.import_module(module_name)
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isclass(obj) and issubclass(obj, Exception):
                continue  # the errors module's docstring shows them
            if inspect.isclass(obj) or inspect.isfunction(obj):
                runnable = [line for line in (obj.__doc__ or "").splitlines()
                            if line.strip().startswith(">>>") and not line.strip()[3:].strip().startswith("#")
                            and line.strip()[3:].strip()]
                assert runnable, f"{module_name}.{name}: docstring has no runnable example (commented lines don't run)"
