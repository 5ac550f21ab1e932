"""core/ never imports bpy: every core module imports in a process where bpy cannot be imported.

Modules are discovered by glob, so new core modules are covered as they appear.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

_BLOCKER = r"""
import importlib, json, sys
BLOCKED = {"bpy", "mathutils", "bmesh", "gpu", "bpy_extras", "_bpy", "addon_utils"}

class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked import of {name!r} (core must not import Blender)")
        return None

sys.meta_path.insert(0, Blocker())
sys.path.insert(0, sys.argv[1])
failed = {}
for mod in json.loads(sys.argv[2]):
    try:
        importlib.import_module(mod)
    except BaseException as e:
        failed[mod] = f"{type(e).__name__}: {e}"
leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print(json.dumps({"failed": failed, "leaked": leaked}))
"""


def core_modules() -> list:
    mods = []
    for p in sorted((REPO / "core").rglob("*.py")):
        rel = p.relative_to(REPO).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods.append(".".join(parts))
    return mods


def test_core_modules_are_discovered():
    mods = core_modules()
    # the data model exists since the first commit; the list grows with the core
    for required in ("core", "core.scene", "core.settings", "core.geometry", "core.visibility"):
        assert required in mods


def test_every_core_module_imports_without_bpy():
    mods = core_modules()
    out = subprocess.run([sys.executable, "-c", _BLOCKER, str(REPO), json.dumps(mods)],
                         capture_output=True, text=True, timeout=300, cwd=str(REPO))
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["failed"] == {}, res["failed"]
    assert res["leaked"] == []


def test_blocker_really_blocks_bpy():
    """The check above would be worthless if the blocker let bpy through."""
    code = _BLOCKER.replace("for mod in json.loads(sys.argv[2]):", "for mod in ['bpy']:")
    out = subprocess.run([sys.executable, "-c", code, str(REPO), "[]"], capture_output=True,
                         text=True, timeout=120)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert "bpy" in res["failed"] and "blocked" in res["failed"]["bpy"]
