"""`slicejax score`: a BRDF.h5 or a measurement table against a reference, on the grid or a
seeded subset; it agrees with what `simulate` prints and with a direct computation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slicejax.cli import main
from slicejax.grid import Grid
from slicejax.io.runs import write_brdf

COARSE = ["--theta-step", "10", "--phi-step", "30"]


@pytest.fixture(scope="module")
def run_h5(tmp_path_factory):
    d = tmp_path_factory.mktemp("score")
    out = d / "run.h5"
    assert main(["simulate", "--material", "kurt-red-velvet", "--n", "400", "--e-s", "28", "--a-s", "180",
                 "--out", str(out), *COARSE, "--json"]) == 0
    return out


def test_a_table_scores_as_simulate_printed(run_h5, capsys):
    assert main(["score", str(run_h5), "--reference", "kurt-red-velvet", *COARSE, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["kind"] == "run" and d["samples"] == 400 and d["reference"] == "kurt-red-velvet"
    assert main(["simulate", "--material", "kurt-red-velvet", "--n", "400", "--e-s", "28", "--a-s", "180",
                 *COARSE, "--json"]) == 0
    simulated = json.loads(capsys.readouterr().out)
    # the fused kernel sums each slab in float32: agreement to float32 rounding of the sums
    assert d["mre_percent"] == pytest.approx(simulated["mre_percent"], rel=1e-6)
    assert np.isfinite(d["log_rmse"]) and d["log_rmse"] > 0


def test_a_dense_brdf_scores_zero_against_itself_and_a_subset_has_an_error_bar(tmp_path, capsys):
    g = Grid(theta_step=10.0, phi_step=30.0, theta_max=80.0)
    rng = np.random.default_rng(0)
    table = (0.1 + rng.random(g.shape)).astype(np.float32)
    a = write_brdf(tmp_path / "a.h5", table, g, {})
    b = write_brdf(tmp_path / "b.h5", table * 1.1, g, {})
    assert main(["score", str(a), "--reference", str(a), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["mre_percent"] == pytest.approx(0.0, abs=1e-9)
    assert main(["score", str(b), "--reference", str(a), "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert full["mre_percent"] == pytest.approx(10.0, rel=1e-5)
    assert main(["score", str(b), "--reference", str(a), "--subset", "500", "--seed", "1", "--json"]) == 0
    sub = json.loads(capsys.readouterr().out)
    assert sub["points"] == 500 and sub["mre_percent"] == pytest.approx(10.0, rel=1e-5)
    assert main(["score", str(b), "--reference", str(a)]) == 0
    assert "MRE 10.000 %" in capsys.readouterr().out


@pytest.mark.parametrize("argv, needle", [
    (["score", "missing.h5", "--reference", "kurt-wood"], "no such file"),
    (["score", "RUN", "--reference", "no-such-material"], "--reference"),
    (["score", "RUN", "--reference", "kurt-wood", "--subset", "1"], "--subset 1"),
])
def test_bad_input_is_one_line(run_h5, capsys, argv, needle):
    argv = [str(run_h5) if a == "RUN" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_baseline_writes_its_reconstruction_and_score_agrees(tmp_path, capsys):
    out = tmp_path / "bary.h5"
    assert main(["baseline", "--method", "barycentric", "--scheme", "3", "--material", "kurt-red-velvet",
                 *COARSE, "--out", str(out), "--json"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert b["out"] == str(out) and out.is_file()
    assert main(["score", str(out), "--reference", "kurt-red-velvet", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["kind"] == "brdf" and s["mre_percent"] == pytest.approx(b["mre_percent"], rel=1e-6)
    assert main(["baseline", "--method", "barycentric", "--scheme", "3", "--material", "kurt-red-velvet",
                 *COARSE, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["mre_percent"] == pytest.approx(b["mre_percent"], rel=1e-9)
