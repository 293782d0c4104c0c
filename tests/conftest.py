"""Fixtures shared by the tests."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def env(tmp_path):
    """The environment of a subprocess started as a user would: the project on PYTHONPATH, and
    Rerun's (and anything else's) config and data under the test's temp dir, not the home folder."""
    return dict(os.environ, PYTHONPATH=str(ROOT), XDG_CONFIG_HOME=str(tmp_path / "xdg_config"),
                XDG_DATA_HOME=str(tmp_path / "xdg_data"))


@pytest.fixture(scope="session")
def firmware_binaries(tmp_path_factory):
    """(firmware .elf, board simulator) built once per session by deploy/arduino's scripts
    (tests/firmware.py: a missing toolchain skips, or fails under CI=true)."""
    from firmware import build

    return build(tmp_path_factory.mktemp("firmware-build"))
