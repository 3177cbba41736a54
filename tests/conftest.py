"""Shared test fixtures and helpers.

The sample panoramas: the checkout's sibling `shared/panoramas` when there is one (more
samples), else the copies the package ships in datagen/data/panoramas. Test modules
that need the folder at import time (parametrisation) import it: `from conftest import ...`.
"""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _sample_folder() -> Path:
    shared = ROOT.parent / "shared" / "panoramas"
    return shared if shared.is_dir() else ROOT / "datagen" / "data" / "panoramas"


SAMPLE_PANORAMAS = _sample_folder()


def sample_dir() -> Path:
    """The folder of sample panoramas."""
    return SAMPLE_PANORAMAS


def sample_panorama(name: str = "interior") -> Path:
    """The path of one sample panorama by name (city, courtyard and interior are always there)."""
    return SAMPLE_PANORAMAS / f"{name}.jpg"


def sample_panorama_files() -> list[Path]:
    return sorted(SAMPLE_PANORAMAS.glob("*.jpg"))


@pytest.fixture(scope="session")
def sample_panoramas() -> Path:
    """The folder of sample panoramas (see the module docstring)."""
    return SAMPLE_PANORAMAS


# The pair tests' data-folder fixtures (defined in pair_support, which reads SAMPLE_PANORAMAS above).
from pair_support import street_dir, streets_dir  # noqa: E402, F401
