"""`slicejax info` (what a file holds) and `slicejax cache list|clean`."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from slicejax.cli import main
from slicejax.grid import Grid
from slicejax.io.runs import write_brdf


def _brdf(path):
    g = Grid(theta_step=40.0, phi_step=120.0, theta_max=80.0)
    write_brdf(path, np.full(g.shape, 0.5, np.float32), g, {"source": "test"})
    return path


def test_info_describes_a_brdf_file(tmp_path, capsys):
    p = _brdf(tmp_path / "b.h5")
    assert main(["info", str(p), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["format"] == "slicejax-brdf" and d["format_version"] == 1
    assert any(ds["name"] == "brdf" and ds["shape"] == [3, 3, 3, 3, 3] and ds["dtype"] == "float32"
               for ds in d["datasets"])
    assert d["provenance"]["source"] == "test"
    assert main(["info", str(p)]) == 0
    assert "slicejax-brdf (version 1)" in capsys.readouterr().out


def test_info_describes_a_plan_and_a_study(tmp_path, capsys):
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"format": "slicejax-plan", "format_version": 1, "n": 55,
                                "samples": [[0, 0, 0, 0]] * 20}))
    assert main(["info", str(plan), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["format"] == "slicejax-plan" and d["contents"]["samples"] == "list of 20"
    study = os.path.join(os.path.dirname(__file__), "..", "studies", "placement-quick", "results.h5")
    assert main(["info", study, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["study"]
    assert s["complete"] and s["cells_done"] == s["cells_total"] > 0


@pytest.mark.parametrize("content, needle", [
    (None, "no such file"), ("dir", "is a directory"), (b"hello", "neither HDF5 nor JSON"),
    (b'{"a": 1}', "without a slicejax format"), (b"\x89HDF\r\n\x1a\nrubbish", "not an HDF5 file"),
])
def test_info_refuses_what_is_not_a_slicejax_file(tmp_path, capsys, content, needle):
    p = tmp_path / "x.h5"
    if content == "dir":
        p.mkdir()
    elif content is not None:
        p.write_bytes(content)
    assert main(["info", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and str(p) in err


def _fill(root, sizes_ages):
    now = time.time()
    for i, (size, age) in enumerate(sizes_ages):
        p = root / "reference" / f"e{i}.h5"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x" * size)
        os.utime(p, (now - age, now - age))


def test_cache_list_and_clean(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path / "c"))
    _fill(tmp_path / "c", [(1000, 10), (2000, 3 * 86400), (4000, 40 * 86400)])
    assert main(["cache", "list", "--json", "--entries"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["namespaces"]["reference"] == {"entries": 3, "bytes": 7000} and len(d["entries"]) == 3
    assert main(["cache", "clean", "--older-than", "30d", "--dry-run", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["deleted"] == 1
    assert len(list((tmp_path / "c" / "reference").iterdir())) == 3  # a dry run deletes nothing
    assert main(["cache", "clean", "--older-than", "30d", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bytes_freed"] == 4000
    # --max-size keeps the most recently used entries that fit
    assert main(["cache", "clean", "--max-size", "1.5k", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) | {"root": None} == {
        "root": None, "dry_run": False, "deleted": 1, "bytes_freed": 2000, "bytes_kept": 1000}
    assert [p.name for p in (tmp_path / "c" / "reference").iterdir()] == ["e0.h5"]
    assert main(["cache", "clean", "--all"]) == 0
    assert not (tmp_path / "c" / "reference").exists()  # empty folders go too


@pytest.mark.parametrize("argv, needle", [
    (["cache", "clean"], "--older-than AGE"), (["cache", "clean", "--max-size", "lots"], "--max-size lots"),
    (["cache", "clean", "--older-than", "soon"], "--older-than soon"),
])
def test_cache_clean_bad_input_is_one_line(tmp_path, monkeypatch, capsys, argv, needle):
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path / "c"))
    _fill(tmp_path / "c", [(10, 0)])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err
    assert len(list((tmp_path / "c" / "reference").iterdir())) == 1


def test_cache_location_honours_xdg(tmp_path, monkeypatch):
    from slicejax.io.cache import cache_dir

    monkeypatch.delenv("SLICEJAX_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "slicejax"
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path / "own"))
    assert cache_dir() == tmp_path / "own"
