"""Every platform of the manifest: the core imports and solves where Unix-only modules are
missing (Windows has no ``resource``), and the peak memory it reports is in MiB."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from core.process_memory import peak_resident_mb

REPO = Path(__file__).resolve().parents[2]

_WITHOUT_RESOURCE = r"""
import json, sys

class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {"resource", "fcntl", "termios", "pwd", "grp"}:
            raise ImportError(f"blocked import of {name!r} (not on Windows)")
        return None

sys.modules.pop("resource", None)
sys.meta_path.insert(0, Blocker())
sys.path.insert(0, sys.argv[1])
from core import solver
from core.settings import SolverSettings
from tools import scenes
sol = solver.solve(scenes.cornell_box(), SolverSettings(refine_tolerance=1e-2))
print(json.dumps({"converged": sol.stats["converged"], "peak": sol.stats["peak_memory_mb"],
                  "resource": "resource" in sys.modules}))
"""


def test_a_solve_runs_where_resource_cannot_be_imported():
    out = subprocess.run([sys.executable, "-c", _WITHOUT_RESOURCE, str(REPO)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["converged"] and not got["resource"], got
    # Linux has no Windows API: unknown, and said so, rather than a guess
    if sys.platform.startswith("linux"):
        assert all(v is None for v in got["peak"].values()), got["peak"]


def test_peak_resident_memory_is_in_mib():
    """With a 200 MiB array written, the peak is at least 190 MiB and below 1 TiB (a KiB/byte
    confusion is a factor 1024 either way), and it never decreases."""
    import numpy as np
    before = peak_resident_mb()
    a = np.ones(200 * 2 ** 20 // 8)
    after = peak_resident_mb()
    assert a.sum() > 0
    assert 190.0 <= after < 1024 * 1024, after
    assert after >= before
