"""Shared fixtures: the repository root, the paper's gains file and its design."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
PAPER_GAINS = REPO / "gains" / "hexa960.toml"


@pytest.fixture(scope="session")
def paper_gains():
    from flightctl.gains import load_gains

    return load_gains(PAPER_GAINS)


@pytest.fixture(scope="session")
def paper_design(paper_gains):
    from flightctl.design import design

    return design(paper_gains)
