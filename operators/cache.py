"""The solution cache: memory plus one ``.npz`` per solution in a cache folder.

A solution depends on the gathered geometry, materials, lamps and sky (``Scene.content_hash()``,
which leaves the camera out) and on the solver settings (``SolverSettings.to_json()``); the key
hashes both. Moving the camera therefore reuses the solution; any other change makes a new key.

The folder is ``$RADIOSITY_CACHE_DIR`` when set, else ``<temp>/radiosity_cache``. Nothing here
imports bpy: the worker thread writes the file right after solving.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from collections import OrderedDict

import numpy as np

#: Solutions kept in memory (most recent last).
MEMORY_SLOTS = 3

_memory: "OrderedDict[str, object]" = OrderedDict()


def user_folder(name: str) -> str:
    """A folder of this extension's own user data (``name`` inside it): Blender's
    ``extension_path_user`` for the installed extension, kept apart from other programs' files
    and removed with the extension; the system temp folder where Blender has none for it (an
    add-on loaded from a path, as the tests do)."""
    root = __package__.rpartition(".")[0] if __package__ else ""
    try:
        import bpy
        base = bpy.utils.extension_path_user(root, create=True)
    except Exception:                    # not installed as an extension, or no bpy
        base = ""
    if not base:
        base = os.path.join(tempfile.gettempdir(), "radiosity")
    return os.path.join(base, name)


def cache_dir() -> str:
    return os.environ.get("RADIOSITY_CACHE_DIR") or user_folder("cache")


_CODE_DIGEST = None
#: The core modules a solution depends on: a cached solution made by other code is not reused.
_SOLUTION_MODULES = ("scene", "geometry", "sampling", "form_factors", "hierarchy", "clusters",
                     "refinement", "shafts", "visibility", "lamps", "sky", "solver", "settings",
                     "importance")


def _code_digest() -> str:
    global _CODE_DIGEST
    if _CODE_DIGEST is None:
        h = hashlib.sha1()
        core_dir = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "core")
        for name in _SOLUTION_MODULES:
            try:
                with open(os.path.join(core_dir, name + ".py"), "rb") as f:
                    h.update(f.read())
            except OSError:
                h.update(name.encode())
        _CODE_DIGEST = h.hexdigest()
    return _CODE_DIGEST


def solution_key(scene, solver_settings, camera_in_key=False) -> str:
    """The cache key of a solve: scene content, settings, core code, and with ``camera_in_key``
    (Refine For: Camera View) the camera it is refined for. Otherwise a solution refined for
    the camera is reused when the camera moves (renders from other views, animations): valid
    everywhere, most accurate for the view it was solved for."""
    h = hashlib.sha1()
    h.update(scene.content_hash().encode())
    h.update(solver_settings.to_json().encode())
    cam = scene.camera
    if camera_in_key and solver_settings.importance == "camera" and cam is not None:
        h.update(np.ascontiguousarray(cam.matrix_world, np.float64).tobytes())
        h.update(repr((cam.kind, int(cam.width), int(cam.height), float(cam.half_width),
                       float(cam.half_height), float(cam.shift_x), float(cam.shift_y))).encode())
    h.update(_code_digest().encode())
    return h.hexdigest()[:20]


def file_for(key: str) -> str:
    return os.path.join(cache_dir(), f"solution_{key}.npz")


def lookup(key: str, scene, use_file: bool = True):
    """(solution, where) with where in {'memory', 'file'}, or (None, None)."""
    sol = _memory.get(key)
    if sol is not None:
        _memory.move_to_end(key)
        # Shading normals are not part of the key (they do not change the solution): the
        # reused solution takes the ones just gathered, so smooth/flat edits show at once.
        sol.scene.poly_vertex_normals = scene.poly_vertex_normals
        return sol, "memory"
    if use_file:
        path = file_for(key)
        if os.path.isfile(path):
            try:
                from ..core.hierarchy import Solution
                sol = Solution.load(path, scene)
            except Exception as e:  # stale format, another scene, truncated file: re-solve
                print(f"Radiosity: ignoring cached solution {path}: {e}")
                return None, None
            remember(key, sol)
            return sol, "file"
    return None, None


def remember(key: str, solution) -> None:
    _memory[key] = solution
    _memory.move_to_end(key)
    while len(_memory) > MEMORY_SLOTS:
        _memory.popitem(last=False)


def store(key: str, solution, use_file: bool = True) -> str | None:
    """Keep ``solution`` in memory and (optionally) on disk; returns the file written."""
    remember(key, solution)
    if not use_file:
        return None
    path = file_for(key)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".part.npz"
    try:
        solution.save(tmp)
        os.replace(tmp, path)
    except Exception as e:  # a cache that cannot be written is not an error of the run
        print(f"Radiosity: could not write the solution cache {path}: {e}")
        try:
            os.remove(tmp)
        except OSError:
            pass
        return None
    return path


def clear(files: bool = True) -> int:
    """Forget every cached solution; returns how many entries (memory + files) were dropped."""
    n = len(_memory)
    _memory.clear()
    if files and os.path.isdir(cache_dir()):
        for name in os.listdir(cache_dir()):
            if name.startswith("solution_") and name.endswith(".npz"):
                try:
                    os.remove(os.path.join(cache_dir(), name))
                    n += 1
                except OSError:
                    pass
    return n


def in_memory() -> list:
    return list(_memory)
