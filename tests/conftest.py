"""Shared test fixtures: the committed INSANE format fixture and scratch copies of it."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"
INSANE_FIXTURE = FIXTURES / "insane"  # campaign.json + mars_fx/mars_fx_sensors/


def load_make_fixture():
    """The fixture generator module (tests/fixtures/make_fixture.py)."""
    spec = importlib.util.spec_from_file_location("make_fixture", FIXTURES / "make_fixture.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def insane_run(tmp_path) -> Path:
    """A scratch copy of the fixture campaign; returns its run folder (mars_fx/)."""
    dest = tmp_path / "campaign"
    shutil.copytree(INSANE_FIXTURE, dest)
    return dest / "mars_fx"
