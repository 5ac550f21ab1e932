"""Session set-up shared by tests/core and tests/blender.

* The repository root goes on ``sys.path`` so that ``import core`` works however pytest is
  started (the root is also the extension package; tests/blender installs it as a real
  extension, ``bl_ext.test_repo.radiosity``).
* Before anything imports bpy: Blender's user folders (``BLENDER_USER_RESOURCES``) and the
  solution cache (``RADIOSITY_CACHE_DIR``) go to a temporary folder, so tests never touch the
  machine's Blender configuration or leave files behind.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

_TMP = Path(tempfile.mkdtemp(prefix="radiosity-tests-"))
os.environ.setdefault("BLENDER_USER_RESOURCES", str(_TMP / "blender_user"))
os.environ.setdefault("RADIOSITY_CACHE_DIR", str(_TMP / "solution_cache"))


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_TMP, ignore_errors=True)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``<repo>/../shared`` (read-only test scenes and references); skips if absent."""
    if not SHARED.is_dir():
        pytest.skip(f"shared data folder {SHARED} is not present")
    return SHARED
