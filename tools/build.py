#!/usr/bin/env python3
"""Build the installable extension zips: ``dist/radiosity-<version>-<platform>.zip``.

1. Download every wheel the manifest names (embreex, cp311 + cp313, each platform) into
   ``wheels/`` with pip, unless already there. ``wheels/`` is never committed.
2. ``blender --command extension build --split-platforms`` when a Blender binary is on PATH,
   else the same tool as a plain script: ``blender_ext.py`` from the bpy wheel of this venv.
3. Validate each zip with the same tool.

usage: python tools/build.py [--output-dir DIST] [--no-download]
"""
from __future__ import annotations

import argparse
import glob
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    tomllib = None

REPO = Path(__file__).resolve().parents[1]


def manifest(path=REPO / "blender_manifest.toml") -> dict:
    with open(path, "rb") as f:
        return tomllib.load(f)


def wheel_tags(filename: str):
    """(distribution, version, python tag, first platform tag) of a wheel file name."""
    parts = Path(filename).name[:-len(".whl")].split("-")
    if len(parts) not in (5, 6):
        raise ValueError(f"not a wheel file name: {filename}")
    dist, version = parts[0], parts[1]
    py, plat = parts[-3], parts[-1]
    return dist, version, py, plat.split(".")[0]


def download_wheels(names, dest: Path) -> list:
    """pip-download each named wheel that is missing from ``dest``; returns the paths."""
    dest.mkdir(parents=True, exist_ok=True)
    out = []
    for rel in names:
        target = REPO / rel
        if not target.exists():
            dist, version, py, plat = wheel_tags(target.name)
            pyver = f"{py[2]}.{py[3:]}"
            cmd = [sys.executable, "-m", "pip", "download", f"{dist}=={version}", "--no-deps",
                   "--only-binary=:all:", "--python-version", pyver, "--platform", plat,
                   "--dest", str(dest), "--quiet"]
            print("+", " ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)
            if not target.exists():
                raise SystemExit(f"pip did not produce {target.name} (got: "
                                 f"{sorted(os.listdir(dest))})")
        out.append(target)
    return out


def blender_ext_tool() -> list:
    """The command prefix of Blender's extension tool."""
    blender = shutil.which("blender")
    if blender:
        return [blender, "--background", "--factory-startup", "--command", "extension"]
    roots = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    for root in roots:
        hits = sorted(glob.glob(os.path.join(root, "bpy", "*", "scripts", "addons_core",
                                             "bl_pkg", "cli", "blender_ext.py")))
        if hits:
            return [sys.executable, hits[-1]]
    raise SystemExit("neither a 'blender' binary nor the bpy module's blender_ext.py was found "
                     "(run this with the venv's python: make build)")


def build(output_dir: Path, download=True) -> list:
    m = manifest()
    if download:
        download_wheels(m.get("wheels", []), REPO / "wheels")
    missing = [w for w in m.get("wheels", []) if not (REPO / w).exists()]
    if missing:
        raise SystemExit(f"wheels missing (run without --no-download): {missing}")
    output_dir.mkdir(parents=True, exist_ok=True)
    for old in output_dir.glob(f"{m['id']}-*.zip"):
        old.unlink()
    tool = blender_ext_tool()
    subprocess.run(tool + ["build", "--source-dir", str(REPO), "--output-dir", str(output_dir),
                           "--split-platforms"], check=True)
    zips = sorted(output_dir.glob(f"{m['id']}-{m['version']}-*.zip"))
    if not zips:
        raise SystemExit(f"the build wrote no zip into {output_dir}")
    for z in zips:
        subprocess.run(tool + ["validate", str(z)], check=True)
    return zips


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--output-dir", default=str(REPO / "dist"))
    p.add_argument("--no-download", action="store_true")
    a = p.parse_args(argv)
    zips = build(Path(a.output_dir), download=not a.no_download)
    for z in zips:
        print(f"built {z} ({z.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
