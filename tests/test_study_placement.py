"""The placement study (issue 5): Eq. (3), configuration errors, a tiny study end to end,
resume after interruption, and Dask against in-process execution.

Every study here uses the same tiny configuration (2 materials, 2 a_s x 2 e_s, 3 budgets,
500 subset points) so the process compiles each placement's cell program once (~15-25 s
each on a loaded 2-core machine) and the other tests reuse the executables.
"""

from __future__ import annotations

import math

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax.cli.study import main
from slicejax.study import placement as pl
from slicejax.study import tables as tb

# a_s = 60 is skipped at every budget (n0 = 379 and 649 > 300) and (180, 20) at n = 60
# (n0 = 89): skipping is exercised while only two placements need compiling.
TINY = """
name = "tiny"
description = "test study"
[placement]
a_s = [60, 180]
e_s = [20, 28]
[budgets]
values = [60, 150, 300]
[materials]
names = ["kurt-purple-satin", "kurt-red-velvet"]
[evaluation]
mode = "subset"
n_points = 500
seed = 3
"""

DATASETS = ("err", "se", "n_used", "exhausted", "done", "skipped", "n0", "a_s", "e_s", "budgets")


@pytest.fixture(scope="module")
def tiny_cfg(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    p.write_text(TINY)
    return p


@pytest.fixture(scope="module")
def baseline(tiny_cfg, tmp_path_factory):
    """An uninterrupted in-process run of the tiny study."""
    out = tmp_path_factory.mktemp("baseline")
    summary = pl.run_study(pl.load_config(tiny_cfg), out, quiet=True)
    return out, summary


def _datasets(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][...] for k in DATASETS}, f.attrs["config"]


def _assert_same(a, b):
    da, ca = _datasets(a)
    db, cb = _datasets(b)
    assert ca == cb
    for k in DATASETS:
        # bit-identical: the same pure task computations on the same inputs
        np.testing.assert_array_equal(da[k], db[k], err_msg=k)


# --------------------------------------------------------------------------- Eq. (3) and tables


def test_eq3_argmin_hand_computed():
    # 2 materials x 2 placements (a_s index 0, 1; one e_s) x 1 budget.
    # m0: P0 = 1, P1 = 2; m1: P0 = 10, P1 = 8. Best: m0 -> 1, m1 -> 8.
    # Eq. (3): P0 = 1/1 + 10/8 = 2.25, P1 = 2/1 + 8/8 = 3.0 -> P0,
    # although P1 has the smaller mean error (5.0 < 5.5): the relative form matters.
    err = np.array([[[[1.0]], [[2.0]]], [[[10.0]], [[8.0]]]])  # (M=2, A=2, E=1, B=1)
    opt = tb.optimum(err)
    assert (opt.ia[0], opt.ie[0]) == (0, 0)
    np.testing.assert_allclose(opt.score[:, 0, 0], [2.25, 3.0])
    assert np.argmin(err.mean(axis=0)[:, 0, 0]) == 1
    # leaving m1 out, P0 wins alone (1 < 2); leaving m0 out, P1 (8 < 10)
    loo = tb.leave_one_out(err)
    assert loo[0].ia[0] == 1 and loo[1].ia[0] == 0


def test_eq3_missing_values_disqualify():
    # P1 lacks material 1 (skipped or not computed): it cannot compete even with a lower error
    err = np.array([[[[3.0, 1.0]], [[1.0, np.nan]]], [[[3.0, 1.0]], [[np.nan, np.nan]]]])
    opt = tb.optimum(err)  # (M=2, A=2, E=1, B=2)
    assert list(opt.ia) == [0, 0]
    assert np.isnan(opt.score[1, 0, 0])
    none = tb.optimum(np.full((2, 2, 1, 1), np.nan))
    assert list(none.ia) == [-1]


def test_table_rows_merge_and_thresholds():
    a_s, e_s = (60.0, 180.0), (20.0, 28.0)
    budgets = [60, 150, 300, 700, 1500]
    n0 = np.array([[649, 379], [89, 55]])
    # per-budget optimum: 28/180, 28/180, 20/180, 28/60 (n0 = 379), 20/60 (n0 = 649)
    opt = tb.Optimum(ia=np.array([1, 1, 1, 0, 0]), ie=np.array([1, 1, 0, 1, 0]),
                     score=np.zeros((2, 2, 5)))
    rows = tb.table_rows(opt, a_s, e_s, budgets, n0)
    got = [(r["n_max"], r["e_s"], r["a_s"]) for r in rows]
    # 20/180 covers n <= 378: the next row's 28/60 needs n >= 379 (extension past 300);
    # 28/60 ends at its last budget 700 (20/60 is possible from 649); the last row ends at the
    # largest budget studied (open only when the budgets reach the paper's 354,061)
    assert got == [(150, 28.0, 180.0), (378, 20.0, 180.0), (700, 28.0, 60.0), (1500, 20.0, 60.0)]
    rows = tb.table_rows(opt, a_s, e_s, budgets[:-1] + [tb.FULL_RANGE], n0)
    assert math.isinf(rows[-1]["n_max"])


def test_subset_terms_ratio_estimator():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.5, 2.0, (400, 3))
    rec = ref * (1 + rng.normal(0, 0.1, (400, 3)))
    ref[0, 1] = 0.0  # left out
    mre, se = pl._subset_terms(jnp.asarray(ref), jnp.asarray(rec))
    ok = ref > 0
    rel = np.abs(ref - rec)[ok] / ref[ok]
    np.testing.assert_allclose(float(mre), 100 * rel.mean(), rtol=1e-12)  # float64 sums
    # clustered standard error ~ std of the per-point means / sqrt(P) (equal channel counts
    # almost everywhere): agree to a few percent
    per_point = np.where(ok, np.abs(ref - rec) / np.where(ok, ref, 1), 0).sum(1) / ok.sum(1)
    assert abs(float(se) / (100 * per_point.std(ddof=1) / np.sqrt(400)) - 1) < 0.05


def test_n0_count_matches_structure():
    from slicejax.slices import Placement, build_structure

    for e, a in [(28, 180), (20, 60), (16, 36), (14, 60)]:
        p = Placement(e_s=e, a_s=a)
        assert pl.n0_of(p) == build_structure(p).n0
    assert pl.n0_of(Placement(e_s=28, a_s=180)) == 55  # paper Sec. 8.4


def test_lobe_padding_is_exact():
    # purple satin has 2 lobes, red velvet 1: stacked, velvet gets a ks = 0 lobe
    cfg = pl._parse(__import__("tomllib").loads(TINY), "tiny")
    (pos, stacked), = pl._brdf_groups(cfg.material_specs, [0, 1])
    velvet = pl._build(cfg.material_specs[1])
    padded = jax.tree.map(lambda x: x[1], stacked)
    d = jnp.asarray(np.deg2rad(np.random.default_rng(1).uniform([0, 0, 0, 0], [80, 360, 80, 360], (256, 4))))
    f = jax.jit(lambda b, d: jax.vmap(b)(d))
    np.testing.assert_array_equal(np.asarray(f(velvet, d)), np.asarray(f(padded, d)))


# --------------------------------------------------------------------------- configuration errors


@pytest.mark.parametrize("bad, needle", [
    ("[placement]\na_s = [25]\n", "a_s = 25 does not divide 360"),
    ("colour = 3\n", "unknown key colour"),
    ("[evaluation]\nmode = 'subset'\nsamples = 10\n", "unknown key evaluation.samples"),
    ("[evaluation]\nmode = 'everything'\n", "evaluation.mode = 'everything'"),
    ("[budgets]\nmin = 100\nmax = 10\n", "budgets.max = 10 must be >= budgets.min = 100"),
    ("[materials]\nnames = ['no-such-material']\n", "'no-such-material' is not in the material library"),
])
def test_config_errors_are_one_line(tmp_path, capsys, bad, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(bad)
    rc = main(["placement", "--config", str(cfg), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert needle in err and str(cfg) in err


def test_missing_results_is_one_line(tmp_path, capsys):
    assert main(["stability", "--from", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no such file" in err


# --------------------------------------------------------------------------- running


@pytest.mark.parametrize("mode", ["subset", "full"])
def test_one_compilation_per_placement(tmp_path, mode):
    """Every cell is one sampling.run of a sampler sharing its placement's geometry (one
    static top-k bound): a placement compiles once, whatever its budgets, in either mode."""
    coarse = TINY.replace('a_s = [60, 180]', 'a_s = [180]').replace(
        'names = ["kurt-purple-satin", "kurt-red-velvet"]', 'names = ["kurt-red-velvet"]')
    coarse = coarse.replace("n_points = 500", "n_points = 200\ntheta_step = 20\nphi_step = 30")
    cfg = tmp_path / "c.toml"
    cfg.write_text(coarse.replace('mode = "subset"', f'mode = "{mode}"'))
    pl._executables.clear()
    res = pl.read_results(pl.run_study(pl.load_config(cfg), tmp_path / "out", quiet=True)["results"])
    assert res.complete
    assert len(pl._executables) == 2  # placements (180, 20) and (180, 28)
    compiled = res.task_compile[0] > 0  # (E, B): budgets whose task compiled
    done = ~res.skipped[0]
    assert done.sum(axis=1).tolist() == [2, 3]  # (180, 20) skips n = 60
    assert compiled.sum(axis=1).tolist() == [1, 1]


def test_tiny_study_end_to_end(tiny_cfg, baseline, tmp_path, capsys):
    import json

    from slicejax.io.tables import load_table

    out, summary = baseline
    assert summary["complete"] and summary["tasks_run"] == 5  # (180,28) x 3 + (180,20) x 2 budgets
    res = pl.read_results(out)
    assert res.err.shape == (2, 2, 2, 3)
    # skipped: every a_s = 60 cell, and e_s = 20, a_s = 180 at n = 60
    np.testing.assert_array_equal(res.skipped[0], np.ones((2, 3), bool))
    np.testing.assert_array_equal(res.skipped[1], [[True, False, False], [False, False, False]])
    assert np.isnan(res.err[:, res.skipped]).all() and np.isfinite(res.err[:, ~res.skipped]).all()
    assert (res.se[:, ~res.skipped] > 0).all()
    want = np.broadcast_to(np.array([60, 150, 300]), res.n_used.shape)
    np.testing.assert_array_equal(res.n_used[:, ~res.skipped], want[:, ~res.skipped])
    assert res.attrs["slicejax_version"] and res.attrs["git_commit"]

    # the CLI on the finished folder: resumes (nothing to compute) and writes the reports,
    # leaving results.h5 (and the commit that computed it) untouched
    before = (out / pl.RESULTS).read_bytes()
    rc = main(["placement", "--config", str(tiny_cfg), "--out", str(out), "--quiet", "--json",
               "--extrapolate", "none"])
    assert rc == 0
    assert (out / pl.RESULTS).read_bytes() == before
    s = json.loads(capsys.readouterr().out)
    assert s["tasks_run"] == 0
    for name in ("table1.md", "table1.csv", "paper_comparison.md", "paper_comparison.csv",
                 "fig6a.png", "fig6b.png", "cost.md"):
        assert (out / name).stat().st_size > 0, name
    for name in ("table1.md", "paper_comparison.md", "cost.md"):
        text = (out / name).read_text()
        assert "python -m slicejax.study placement" in text and res.attrs["git_commit"] in text
    rows = load_table(out / "table1.csv")  # what slicejax plan/simulate --table read
    # the tiny study stops below 354,061 samples: its last row ends at its largest budget
    assert rows[-1][0] == max(res.config.budgets) and all(a == 180 for _, _, a in rows)
    assert [r["n_max"] for r in s["table1"]][-1] == max(res.config.budgets)

    assert main(["stability", "--from", str(out), "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert (out / "fig17.png").stat().st_size > 0 and "mean over materials" in (out / "table3.md").read_text().lower()
    assert st["mean"] >= 1.0 and len(st["table3"]) == 2


def test_resume_after_interruption_is_identical(tiny_cfg, baseline, tmp_path):
    cfg = pl.load_config(tiny_cfg)
    out = tmp_path / "resumed"
    first = pl.run_study(cfg, out, quiet=True, stop_after=1)  # killed after one task
    assert not first["complete"] and first["tasks_run"] == 1
    # a kill during a write leaves at most a stray temporary file: ignored
    (out / ".results.h5.tmp99999").write_bytes(b"partial")
    second = pl.run_study(cfg, out, quiet=True)
    assert second["complete"] and second["tasks_run"] == 4  # nothing recomputed
    _assert_same(baseline[0] / "results.h5", out / "results.h5")
    assert pl.run_study(cfg, out, quiet=True)["tasks_run"] == 0


def test_resume_with_other_config_is_one_line_error(tiny_cfg, baseline, tmp_path, capsys):
    other = tmp_path / "other.toml"
    other.write_text(TINY.replace("seed = 3", "seed = 4"))
    rc = main(["placement", "--config", str(other), "--out", str(baseline[0]), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "different configuration" in err and "evaluation.seed" in err
    assert err.endswith("; use --restart to discard it, or another --out")  # worded by the command


def test_store_mismatch_is_advised():
    from slicejax.errors import Advised

    e = pl.StoreMismatch("results.h5 was computed with jax_enable_x64=False", "precision")
    assert isinstance(e, Advised) and isinstance(e, pl.StudyConfigError) and e.advice == "precision"
    assert "--" not in str(e)  # the library names no option; the command adds how to go on


def test_dask_matches_in_process(tiny_cfg, baseline, tmp_path):
    distributed = pytest.importorskip("distributed")
    cfg = pl.load_config(tiny_cfg)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        s = pl.run_study(cfg, tmp_path / "dask", scheduler=client, quiet=True)
    assert s["complete"] and s["tasks_run"] == 5
    _assert_same(baseline[0] / "results.h5", tmp_path / "dask" / "results.h5")


@pytest.mark.slow
def test_dask_worker_processes_match_in_process(tiny_cfg, baseline, tmp_path):
    """Separate worker processes compile their own programs (and adopt the client's x64
    setting): still bit-identical on the same machine."""
    distributed = pytest.importorskip("distributed")
    cfg = pl.load_config(tiny_cfg)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        s = pl.run_study(cfg, tmp_path / "dask", scheduler=cluster.scheduler_address, quiet=True)
        assert client.status == "running"
    assert s["complete"]
    _assert_same(baseline[0] / "results.h5", tmp_path / "dask" / "results.h5")


@pytest.mark.slow
def test_subset_of_the_whole_grid_equals_full_mode(tmp_path):
    """Subset mode with every point of a coarse grid scores exactly what full mode scores:
    the pointwise and the grid reconstructions agree, and so do the two MRE sums."""
    coarse = TINY.replace('a_s = [60, 180]', 'a_s = [180]').replace('e_s = [20, 28]', 'e_s = [28]')
    coarse = coarse.replace("n_points = 500", "n_points = 3600\ntheta_step = 20\nphi_step = 30")
    sub, full = tmp_path / "sub.toml", tmp_path / "full.toml"
    sub.write_text(coarse)
    full.write_text(coarse.replace('mode = "subset"', 'mode = "full"'))
    rs = pl.read_results(pl.run_study(pl.load_config(sub), tmp_path / "s", quiet=True)["results"])
    rf = pl.read_results(pl.run_study(pl.load_config(full), tmp_path / "f", quiet=True)["results"])
    np.testing.assert_array_equal(rs.n_used, rf.n_used)
    # Full mode scores in float32 (|rec * (1/ref) - 1| per value, the grid kernel's layout),
    # subset mode in float64 (|ref - rec| / ref): the same reconstruction agrees to float32
    # rounding, a few 1e-8 relative here (measured 3.8e-8); a wrong reconstruction at even
    # one of the 10,800 points would differ by far more.
    np.testing.assert_allclose(rs.err, rf.err, rtol=1e-6)
    assert (rf.se[np.isfinite(rf.se)] == 0).all()
