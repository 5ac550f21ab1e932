"""The manifest and the built zips (``tools/build.py``, the same as ``make build``)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
import build as build_tool  # noqa: E402

SEMVER = re.compile(r"^\d+\.\d+\.\d+(?:-[0-9A-Za-z.-]+)?$")
# embreex 4.4.0.post1 publishes wheels for exactly these (blender_conventions.md §1.4)
WHEEL_PLATFORM = {"linux-x64": "manylinux", "windows-x64": "win_amd64",
                  "macos-arm64": "macosx_13_0_arm64", "macos-x64": "macosx_13_0_x86_64"}


@pytest.fixture(scope="module")
def manifest():
    with open(REPO / "blender_manifest.toml", "rb") as f:
        return tomllib.load(f)


def test_manifest_required_fields(manifest):
    assert manifest["schema_version"] == "1.0.0"
    assert manifest["id"] == "radiosity"
    assert manifest["id"].isidentifier() and "__" not in manifest["id"]
    assert SEMVER.match(manifest["version"]), manifest["version"]
    assert manifest["name"] == "Radiosity"
    tagline = manifest["tagline"]
    assert 0 < len(tagline) <= 64 and (tagline[-1].isalnum() or tagline[-1] in ")]}")
    assert manifest["maintainer"]
    assert manifest["type"] == "add-on"
    assert manifest["blender_version_min"] == "4.5.0"
    assert re.match(r"^\d+\.\d+\.\d+$", manifest["blender_version_min"])
    assert manifest["license"] == ["SPDX:GPL-3.0-or-later"]
    assert "build" in manifest and "generated" not in manifest["build"]


def test_manifest_permissions(manifest):
    perms = manifest["permissions"]
    assert set(perms) == {"files"}
    reason = perms["files"]
    assert 0 < len(reason) <= 64 and reason[-1].isalnum()


def test_manifest_wheels_cover_each_platform_and_python(manifest):
    wheels = manifest["wheels"]
    assert all(w.startswith("./wheels/") and w.endswith(".whl") for w in wheels)
    tags = [build_tool.wheel_tags(w) for w in wheels]
    # only embreex: numpy and OpenImageIO come with Blender and must never be shipped
    assert {t[0] for t in tags} == {"embreex"}
    assert set(manifest["platforms"]) == set(WHEEL_PLATFORM)
    for plat, marker in WHEEL_PLATFORM.items():
        pys = sorted(t[2] for t in tags if t[3].startswith(marker))
        assert pys == ["cp311", "cp313"], (plat, pys)


def test_manifest_excludes_tests_and_caches(manifest):
    pats = manifest["build"]["paths_exclude_pattern"]
    for needed in ("__pycache__/", "/tests/", "/bench/", ".*", "/tools/"):
        assert needed in pats
    assert "paths" not in manifest["build"]


def test_source_tree_validates_with_blender_tool():
    tool = build_tool.blender_ext_tool()
    out = subprocess.run(tool + ["validate", str(REPO)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


# ------------------------------------------------------------------------------- the zips
@pytest.fixture(scope="module")
def built(tmp_path_factory, manifest):
    out = tmp_path_factory.mktemp("dist")
    try:
        build_tool.download_wheels(manifest["wheels"], REPO / "wheels")
    except (subprocess.CalledProcessError, SystemExit) as e:
        pytest.skip(f"cannot download the embreex wheels from PyPI: {e}")
    return build_tool.build(out, download=False)


def test_one_zip_per_platform_with_its_wheels(built, manifest):
    by_plat = {}
    for z in built:
        with zipfile.ZipFile(z) as zf:
            names = zf.namelist()
            m = tomllib.loads(zf.read("blender_manifest.toml").decode())
        gen = m["build"]["generated"]
        assert len(gen["platforms"]) == 1
        plat = gen["platforms"][0]
        by_plat[plat] = z
        # every wheel the zip's manifest names is inside it, and only this platform's
        for w in gen["wheels"]:
            assert w[2:] in names, (z.name, w)
            assert build_tool.wheel_tags(w)[3].startswith(WHEEL_PLATFORM[plat])
        assert sorted(build_tool.wheel_tags(w)[2] for w in gen["wheels"]) == ["cp311", "cp313"]
        assert sorted(n for n in names if n.endswith(".whl")) == sorted(w[2:] for w in
                                                                        gen["wheels"])
    assert set(by_plat) == set(manifest["platforms"])


def test_zip_has_the_package_and_nothing_else(built):
    src = {str(p.relative_to(REPO)) for d in ("core", "operators", "ui")
           for p in (REPO / d).rglob("*.py")}
    src.add("__init__.py")
    for z in built:
        with zipfile.ZipFile(z) as zf:
            names = set(zf.namelist())
        assert src <= names, sorted(src - names)
        bad = [n for n in names if n.startswith(("tests/", "bench/", "tools/", ".", "dist/",
                                                 "out/", "requirements/"))
               or "__pycache__" in n or n.endswith((".pyc", ".npz", ".blend", ".blend1"))
               or "/." in n or n in ("Makefile", "pytest.ini")]
        assert bad == [], (z.name, bad)


_INSTALL = textwrap.dedent(r"""
    import importlib, json, os, sys, tempfile
    os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp()
    import bpy
    repo = bpy.context.preferences.extensions.repos.new(
        name="ZipTest", module="zip_test", custom_directory=tempfile.mkdtemp(), source='USER')
    r = bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="zip_test",
                                                  enable_on_install=True)
    mod = importlib.import_module("bl_ext.zip_test.radiosity")
    import glob
    ur = os.environ["BLENDER_USER_RESOURCES"]
    site = glob.glob(os.path.join(ur, "extensions", ".local", "lib", "python*",
                                  "site-packages"))
    out = {"site": site, "extracted": sorted(os.listdir(site[0])) if site else [],
           "on_path": bool(site) and site[0] in sys.path,"result": sorted(r), "module": mod.__name__,
           "has_solve": hasattr(bpy.types, "RADIOSITY_OT_solve") or
                        "solve" in dir(bpy.ops.radiosity),
           "panel": hasattr(bpy.types, "RADIOSITY_PT_render")}
    print("RESULT " + json.dumps(out))
""")


def test_built_zip_installs_and_enables(built, tmp_path):
    if not sys.platform.startswith("linux"):
        pytest.skip("installs the linux-x64 zip")
    pytest.importorskip("bpy")
    z = next(z for z in built if z.name.endswith("linux_x64.zip"))
    out = subprocess.run([sys.executable, "-c", _INSTALL, str(z)], capture_output=True,
                         text=True, timeout=300, cwd=str(tmp_path))
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    assert out.returncode == 0 and line, out.stdout[-3000:] + out.stderr[-3000:]
    res = json.loads(line[0][7:])
    assert res["result"] == ["FINISHED"]
    assert res["module"] == "bl_ext.zip_test.radiosity"
    assert res["panel"] and res["has_solve"]
    # Blender extracted the embreex wheel into the extensions' shared site-packages
    py = f"python{sys.version_info[0]}.{sys.version_info[1]}"
    assert len(res["site"]) == 1 and py in res["site"][0], res
    assert "embreex" in res["extracted"], res
    assert any(n.startswith("embreex-4.4.0.post1") and n.endswith(".dist-info")
               for n in res["extracted"]), res
    assert not any(n.startswith(("numpy", "OpenImageIO")) for n in res["extracted"]), res
