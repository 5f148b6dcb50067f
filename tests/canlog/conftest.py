"""Shared fixtures for the log decoder tests: the project DBC and python-can written logs."""

from __future__ import annotations

import cantools
import pytest

from canlog import synth
from controller import layout


@pytest.fixture(scope="session")
def project_db() -> cantools.database.Database:
    return layout.load_database(layout.default_dbc_path())


@pytest.fixture(scope="session")
def project_layouts(project_db):
    layouts, skipped = layout.compile_database(project_db, skip_unsupported=True)
    assert not skipped
    return layouts


@pytest.fixture(scope="session")
def frames_10k(project_layouts):
    return synth.random_frames(project_layouts, 10_000, seed=7, random_sa=True)
