"""The wheel works without the repository: built from a copy of the sources, installed into a
fresh folder and run from a folder outside the checkout (its data come from the package)."""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _backend() -> str | None:
    """Why the build backend cannot build this project without isolation, or None."""
    try:
        v = importlib.metadata.version("setuptools")
    except importlib.metadata.PackageNotFoundError:
        return "setuptools is not installed"
    major = int(v.split(".")[0])
    return None if major >= 77 else f"setuptools {v} is older than 77 (the SPDX license string)"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    why = _backend()
    if why:  # the test extras bring it: pip install -e '.[test]' (make test)
        pytest.skip(f"{why}: pip install 'setuptools>=77'")
    d = tmp_path_factory.mktemp("wheel")
    src = d / "src"  # a copy: building in the checkout would leave build/ and egg-info there
    src.mkdir()
    for f in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / f, src / f)
    shutil.copytree(ROOT / "slicejax", src / "slicejax", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(d / "dist"), str(src)], check=True, cwd=d)
    (wheel,) = (d / "dist").glob("slicejax-*.whl")
    site = d / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    "--target", str(site), str(wheel)], check=True, cwd=d)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "SLICEJAX_MATERIALS")}
    env["PYTHONPATH"] = str(site)  # ahead of the venv's editable install of the checkout
    work = d / "work"
    work.mkdir()
    return wheel, site, env, work


def _run(args, installed):
    _, site, env, work = installed
    r = subprocess.run([str(site / "bin" / "slicejax"), *args], cwd=work, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def test_wheel_contents(installed):
    wheel = installed[0]
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("slicejax/cli/main.py", "slicejax/data/materials/kurt-wood.toml",
              "slicejax/data/placement/paper_table1.toml", "slicejax/data/placement/table1.csv",
              "slicejax/data/devices/generic-4axis.toml"):
        assert f in names, f


def test_installed_cli_runs_outside_the_checkout(installed):
    _, site, env, work = installed
    where = subprocess.run([sys.executable, "-c", "import slicejax; print(slicejax.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, check=True).stdout
    assert Path(where.strip()).is_relative_to(site)
    lib = json.loads(_run(["materials", "--json"], installed).stdout)["materials"]
    assert len(lib) == len(list((ROOT / "slicejax" / "data" / "materials").glob("*.toml")))
    assert "kurt-wood" in {m["name"] for m in lib}
    # no --e-s/--a-s: the placement comes from the table shipped in the package
    r = _run(["simulate", "--material", "kurt-wood", "--n", "400", "--no-mre", "--out", "run.h5",
              "--json"], installed)
    assert json.loads(r.stdout)["n"] == 400
    assert str(site / "slicejax" / "data" / "placement" / "table1.csv") in r.stderr
    assert (work / "run.h5").is_file()
    _run(["plan", "--n", "400", "--no-estimate", "--out", "p.json"], installed)  # the shipped profile
    assert (work / "p.json").is_file()


def test_shipped_placement_table_is_the_studys():
    """`make placement-table` copies the study's result into the package; they must agree."""
    shipped = ROOT / "slicejax" / "data" / "placement" / "table1.csv"
    assert shipped.read_bytes() == (ROOT / "studies" / "placement-quick" / "table1.csv").read_bytes(), (
        "studies/placement-quick/table1.csv changed: run `make placement-table` to ship it, then commit")
