"""Shared fixtures: paths into ../shared (data, golden files), small real images."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def shared_path(*parts: str) -> Path:
    """A path into ../shared; its absence skips the test, or fails it where the fixtures must exist.

    ``.ci/run`` sets ``NIGHTDAY_REQUIRE_SHARED=1``: CI has ../shared, so a missing file there
    is a broken setup, not a reason to skip the fidelity tests.
    """
    path = SHARED.joinpath(*parts)
    if not path.exists():
        message = f"{path} is not available (the ../shared fixtures are needed)"
        if os.environ.get("NIGHTDAY_REQUIRE_SHARED") == "1":
            pytest.fail(message + "; NIGHTDAY_REQUIRE_SHARED=1 says they must be there")
        pytest.skip(message)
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
