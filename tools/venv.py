#!/usr/bin/env python3
"""Create (or re-create) the virtual environment for this machine's Python, idempotently.

``python tools/venv.py --venv DIR --requirements FILE``: when ``DIR`` holds a venv made from the
same requirements (a stamp with the file's SHA-256, or, for a venv made by hand, every
``name==version`` pin installed), nothing happens; otherwise the venv is built from scratch with
``pip install -r FILE`` (pip's cache in ~/.cache/pip makes that fast the second time).
"""
from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

STAMP = ".radiosity-requirements.sha256"

_CHECK = r"""
import sys
from importlib import metadata
bad = []
for line in open(sys.argv[1]):
    line = line.split("#")[0].strip()
    if "==" in line:
        name, ver = [x.strip() for x in line.split("==", 1)]
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            have = None
        if have != ver:
            bad.append(f"{name}: want {ver}, have {have}")
print("\n".join(bad))
sys.exit(1 if bad else 0)
"""


def venv_python(venv: Path) -> Path:
    return venv / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def pins_satisfied(py: Path, req: Path) -> bool:
    r = subprocess.run([str(py), "-c", _CHECK, str(req)], capture_output=True, text=True)
    return r.returncode == 0


def ensure(venv: Path, req: Path) -> None:
    if not req.is_file():
        v = f"{sys.version_info[0]}.{sys.version_info[1]}"
        raise SystemExit(f"no requirements for Python {v} ({req}): use Python 3.11 (Blender "
                         f"4.5 LTS) or 3.13 (Blender 5.3), e.g. make test PYTHON=python3.13")
    digest = hashlib.sha256(req.read_bytes()).hexdigest()
    py = venv_python(venv)
    stamp = venv / STAMP
    if py.exists():
        if stamp.is_file() and stamp.read_text().strip() == digest:
            return
        if not stamp.is_file() and pins_satisfied(py, req):
            stamp.write_text(digest + "\n")              # adopt a venv made by hand
            return
        print(f"{venv}: requirements changed, re-creating", flush=True)
        shutil.rmtree(venv)
    print(f"creating {venv} for Python {sys.version.split()[0]} from {req}", flush=True)
    venv.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(py), "-m", "pip", "install", "--disable-pip-version-check", "-q",
                    "-r", str(req)], check=True)
    if not pins_satisfied(py, req):
        raise SystemExit(f"{venv}: installed versions do not match {req}")
    stamp.write_text(digest + "\n")
    print(f"{venv} ready", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--venv", required=True)
    p.add_argument("--requirements", required=True)
    a = p.parse_args(argv)
    ensure(Path(a.venv), Path(a.requirements))
    return 0


if __name__ == "__main__":
    sys.exit(main())
