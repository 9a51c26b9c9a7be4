"""The command line as a user runs it: main([...]) in-process, plus one real process."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from slicejax.cli import main
from slicejax.io.tables import PAPER_TABLE


def run_cli(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_slices_sparsest_reports_55(capsys):
    rc, out, _ = run_cli(capsys, "slices", "--e-s", "28", "--a-s", "180", "--json")
    assert rc == 0
    d = json.loads(out)
    assert d["n0"] == 55
    assert d["elevations"] == [0, 28, 56, 80]
    assert d["subspaces"] == 16
    assert set(d["slices"]) == {"axial", "diagonal", "horizontal"}


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["slices", "--e-s", "10", "--a-s", "7"], "a_s = 7 must divide 360"),
        (["slices", "--e-s", "0", "--a-s", "36"], "e_s = 0 must be > 0"),
        (["slices", "--e-s", "10", "--a-s", "36", "--theta-max", "95"], "theta_max = 95"),
        (["simulate", "--material", "no-such", "--n", "100", "--no-mre"], "'no-such' is not in the library"),
        (["simulate", "--material", "lambert-grey", "--n", "40", "--e-s", "28", "--a-s", "180",
          "--no-mre"], "smaller than n0 = 55"),
        (["simulate", "--material", "lambert-grey", "--n", "-3", "--no-mre"], "--n -3"),
        (["simulate", "--bsdf", "/nonexistent.bsdf", "--n", "100", "--no-mre"], "no such file"),
        (["reconstruct", "/nonexistent.h5", "--out", "x.h5"], "no such file"),
    ],
)
def test_bad_input_is_one_line_exit_2(capsys, argv, msg):
    rc, out, err = run_cli(capsys, *argv)
    assert rc == 2
    assert msg in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_materials_json_lists_library(capsys):
    rc, out, _ = run_cli(capsys, "materials", "--json")
    mats = json.loads(out)["materials"]
    names = {m["name"] for m in mats}
    assert "lambert-grey" in names and "kurt-brushed-aluminium" in names
    assert all({"name", "model", "source"} <= set(m) for m in mats)


def test_eval_csv_and_json(capsys, tmp_path):
    f = tmp_path / "dirs.csv"
    f.write_text("theta_i,phi_i,theta_v,phi_v\n30,0,30,180\n10,20,50,80\n")
    rc, out, _ = run_cli(capsys, "eval", "--material", "lambert-grey", str(f), "--json")
    assert rc == 0
    vals = np.array(json.loads(out)["values"])
    np.testing.assert_allclose(vals, 0.5 / np.pi, rtol=1e-6)  # kd = 0.5 grey
    rc, out, _ = run_cli(capsys, "eval", "--material", "lambert-grey", str(f))
    assert out.splitlines()[0] == "theta_i,phi_i,theta_v,phi_v,r,g,b" and len(out.splitlines()) == 3
    assert out.splitlines()[2].startswith("10,20,50,80,")  # each row echoes its directions
    f.write_text("theta_i,phi_i,theta_v,phi_v\n")
    rc, out, err = run_cli(capsys, "eval", "--material", "lambert-grey", str(f))
    assert rc == 2 and out == "" and "no direction pairs" in err  # a header alone is no data
    f.write_text("30,0,30\n")
    rc, _, err = run_cli(capsys, "eval", "--material", "lambert-grey", str(f))
    assert rc == 2 and "expected 4" in err


def test_simulate_then_reconstruct_roundtrip(capsys, tmp_path):
    run = tmp_path / "run.h5"
    rc, out, err = run_cli(capsys, "simulate", "--material", "kurt-red-velvet", "--n", "700",
                           "--table", str(PAPER_TABLE), "--out", str(run), "--theta-step", "10",
                           "--phi-step", "30", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["n"] == 700 and (d["e_s"], d["a_s"]) == (20, 180)  # paper Table 1: n <= 932
    assert 0 < d["mre_percent"] < 100
    with h5py.File(run) as f:
        assert f["samples/directions"].shape == (700, 4)
        assert f["samples/values"].shape == (700, 3)
        assert f["samples/step"][0] == 0 and f["samples/step"][-1] == 10
    out_h5 = tmp_path / "brdf.h5"
    rc, out, err = run_cli(capsys, "reconstruct", str(run), "--out", str(out_h5),
                           "--theta-step", "10", "--phi-step", "30", "--json")
    assert rc == 0, err
    with h5py.File(out_h5) as f:
        assert f["brdf"].shape == (9, 9, 12, 12, 3)
        assert f.attrs["format"] == "slicejax-brdf"
    # the dense BRDF is usable by eval
    dirs = tmp_path / "d.csv"
    dirs.write_text("20,0,40,180\n")
    rc, out, err = run_cli(capsys, "eval", "--brdf", str(out_h5), str(dirs), "--json")
    assert rc == 0, err
    assert np.all(np.array(json.loads(out)["values"]) > 0)


def test_reconstruct_rejects_a_foreign_file(capsys, tmp_path):
    bad = tmp_path / "x.h5"
    with h5py.File(bad, "w") as f:
        f["a"] = 1
    rc, _, err = run_cli(capsys, "reconstruct", str(bad), "--out", str(tmp_path / "o.h5"))
    assert rc == 2 and "expected 'slicejax-run'" in err
    assert not (tmp_path / "o.h5").exists()


def test_console_entry_point_runs_as_a_process():
    p = subprocess.run([sys.executable, "-m", "slicejax", "slices", "--e-s", "28", "--a-s", "180",
                        "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["n0"] == 55
    p = subprocess.run([sys.executable, "-m", "slicejax", "slices", "--e-s", "28", "--a-s", "7"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "must divide 360" in p.stderr


def _small_run(capsys, tmp_path):
    run = tmp_path / "run.h5"
    rc, _, err = run_cli(capsys, "simulate", "--material", "lambert-grey", "--n", "100", "--e-s", "28",
                         "--a-s", "180", "--no-mre", "--out", str(run))
    assert rc == 0, err
    return run


def _edited(src, dst, **datasets):
    import shutil

    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        for name, fn in datasets.items():
            d = f["samples"][name]
            data = fn(d[...])
            del f["samples"][name]
            f["samples"].create_dataset(name, data=data)
    return dst


@pytest.mark.parametrize("edit, msg", [
    (dict(values=lambda v: np.where(np.arange(v.size).reshape(v.shape) == 4, 1e300, v)), "beyond float32"),
    (dict(values=lambda v: v[:0], directions=lambda d: d[:0], step=lambda s: s[:0]), "is empty"),
    (dict(step=lambda s: np.where(np.arange(s.size) == 3, -4, s)), "step[3] = -4 is negative"),
])
def test_reconstruct_refuses_invalid_tables(capsys, tmp_path, edit, msg):
    bad = _edited(_small_run(capsys, tmp_path), tmp_path / "bad.h5", **edit)
    before = bad.read_bytes()
    rc, _, err = run_cli(capsys, "reconstruct", str(bad), "--out", str(tmp_path / "b.h5"),
                         "--theta-step", "10", "--phi-step", "30")
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    assert bad.read_bytes() == before and not (tmp_path / "b.h5").exists()


@pytest.mark.parametrize("argv, msg", [
    (["slices", "--e-s", "1e308", "--a-s", "180"], "at most theta_max"),
    (["simulate", "--material", "lambert-grey", "--n", "100", "--e-s", "28", "--a-s", "180",
      "--theta-step", "1e308"], "must divide theta_max"),
    (["simulate", "--material", "lambert-grey", "--n", "100", "--e-s", "28", "--a-s", "180",
      "--phi-step", "720"], "must divide 360"),
])
def test_oversized_steps_are_one_line_exit_2(capsys, argv, msg):
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, err


def test_eval_folds_huge_azimuths_before_float32(capsys, tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("30,280,30,180\n30,1e10,30,180\n")  # 1e10 = 280 (mod 360)
    rc, out, err = run_cli(capsys, "eval", str(p), "--material", "kurt-brushed-aluminium", "--json")
    assert rc == 0, err
    v = np.asarray(json.loads(out)["values"])
    np.testing.assert_allclose(v[1], v[0], rtol=1e-5)


def test_error_lines_are_cut_at_300_characters():
    from slicejax.cli import error_line

    line = error_line("slicejax simulate", "x" * 5000)
    assert len(line) == 300 and line.endswith("...") and "\n" not in line
