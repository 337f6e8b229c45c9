"""Shared fixtures: paths into ../shared (data, golden files), small real images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def shared_path(*parts: str) -> Path:
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is not available (the ../shared fixtures are needed)")
    return path


@pytest.fixture(scope="session")
def vlfeat_tokyo() -> dict[str, np.ndarray]:
    with np.load(shared_path("fixtures", "vlfeat_reference", "tokyo247_pair.npz")) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="session")
def gardens_point() -> Path:
    return shared_path("datasets", "gardens_point")


@pytest.fixture(scope="session")
def tokyo_pair() -> Path:
    return shared_path("datasets", "tokyo247_pair")


@pytest.fixture(scope="session")
def todaygan_fixture() -> Path:
    return shared_path("fixtures", "todaygan_original_ngf8")
