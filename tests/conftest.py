"""Shared fixtures: the repository's ``fixtures/`` folder and small rendered takes."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "fixtures"


@pytest.fixture(scope="session")
def fixtures() -> Path:
    """The repository's ``fixtures/`` folder: real recordings the tests read (README.md there
    says what each is, where it is from and its licence)."""
    return FIXTURES


@pytest.fixture(scope="session")
def small_take_source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4-camera, 30-frame take of the packaged walk; copy it before changing it."""
    from openmocap.synthetic.take import render_take

    return render_take(tmp_path_factory.mktemp("takes") / "walk", n_cameras=4, n_frames=30)


@pytest.fixture
def small_take(small_take_source: Path, tmp_path: Path) -> Path:
    """A private copy of the small take, free to damage."""
    return Path(shutil.copytree(small_take_source, tmp_path / "walk"))
