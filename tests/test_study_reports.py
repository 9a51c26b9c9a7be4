"""Placement-study reports of an unfinished run (--report-only), the full protocol's run
order, and the guard that keeps study commands from rewriting checked-in results."""

from __future__ import annotations

import hashlib
import subprocess

import pytest
from test_study_placement import TINY  # the same tiny study: its compiled programs are shared

from slicejax.cli.study import main
from slicejax.study import placement as pl
from slicejax.study import report


@pytest.fixture(scope="module")
def partial(tmp_path_factory):
    """The tiny study stopped after three tasks: only the smallest budget is finished."""
    d = tmp_path_factory.mktemp("partial")
    cfg = d / "tiny.toml"
    cfg.write_text(TINY)
    out = d / "out"
    s = pl.run_study(pl.load_config(cfg), out, quiet=True, stop_after=3)
    assert not s["complete"]
    return cfg, out


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_report_only_writes_the_finished_budgets_and_computes_nothing(partial, monkeypatch, capsys):
    cfg, out = partial
    before = _sha(out / pl.RESULTS)
    res = pl.read_results(out)
    assert report.complete_budgets(res) == [0]

    def no_measuring():
        raise AssertionError("a report-only rewrite measured a timing")

    monkeypatch.setattr(report, "per_point_cost", no_measuring)
    rc = main(["placement", "--config", str(cfg), "--out", str(out), "--report-only", "--json"])
    assert rc == 0
    assert _sha(out / pl.RESULTS) == before  # nothing computed, nothing rewritten
    table = (out / "table1.csv").read_text().splitlines()
    assert table[0] == "n_max,e_s,a_s" and len(table) == 2
    assert float(table[1].split(",")[0]) <= 60  # closed at the largest finished budget
    md = (out / "table1.md").read_text()
    assert "State: partial" in md and "n <= 60" in md
    assert "State: partial" in (out / "cost.md").read_text()
    assert '"state": "partial"' in capsys.readouterr().out


def test_report_only_without_results_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    rc = main(["placement", "--config", str(cfg), "--out", str(tmp_path / "none"), "--report-only"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "no such file" in err


def test_full_mode_runs_budget_by_budget():
    cfg = pl.load_config(pl.DEFAULT_CONFIG)
    assert cfg.evaluation.mode == "full"
    tasks = pl.plan_tasks(cfg, pl.placement_n0(cfg))
    keys = [(t.ib, t.ia, t.ie, t.im) for t in tasks]
    assert keys == sorted(keys)
    first_big = next(i for i, t in enumerate(tasks) if t.ib[0] == len(cfg.budgets) - 1)
    assert all(t.ib[0] < len(cfg.budgets) - 1 for t in tasks[:first_big])
    assert len(cfg.materials) <= pl.MAX_FULL_REFERENCES  # the references stay in memory


def _git(folder, *args):
    subprocess.run(["git", *args], cwd=folder, check=True, capture_output=True,
                   env={"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t", "HOME": str(folder), "PATH": "/usr/bin:/bin"})


def test_checked_in_results_are_not_rewritten_unless_asked(partial, tmp_path, capsys):
    cfg, src = partial
    repo = tmp_path / "repo"
    out = repo / "studies" / "placement"
    out.mkdir(parents=True)
    (out / pl.RESULTS).write_bytes((src / pl.RESULTS).read_bytes())
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "commit", "-qm", "results")
    before = _sha(out / pl.RESULTS)
    rc = main(["placement", "--config", str(cfg), "--out", str(out), "--report-only"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "checked-in" in err and "--update-checked-in" in err and "results.h5" in err
    assert sorted(p.name for p in out.iterdir()) == [pl.RESULTS]  # nothing written
    rc = main(["placement", "--config", str(cfg), "--out", str(out), "--report-only",
               "--update-checked-in", "--extrapolate", "none"])
    assert rc == 0 and (out / "table1.csv").is_file()
    assert _sha(out / pl.RESULTS) == before


def test_stability_of_an_unfinished_study_reports_its_finished_budgets(partial, tmp_path):
    _, src = partial
    rc = main(["stability", "--from", str(src), "--out", str(tmp_path)])
    assert rc == 0
    assert "State: partial" in (tmp_path / "table3.md").read_text()


def test_full_mode_with_the_default_method_is_identical_on_two_dask_workers(tmp_path):
    """The full protocol's evaluation (full grid, PCHIP, log transform), on a coarse grid:
    in-process and on two local Dask workers, bit for bit."""
    distributed = pytest.importorskip("distributed")
    import h5py
    import numpy as np

    coarse = TINY.replace("a_s = [60, 180]", "a_s = [180]").replace("n_points = 500", "n_points = 100")
    coarse = coarse.replace('mode = "subset"', 'mode = "full"\ninterp = "pchip"\ntransform = "log"\n'
                            'transform_rel = 1e-4\ntheta_step = 20\nphi_step = 30')
    p = tmp_path / "full.toml"
    p.write_text(coarse)
    cfg = pl.load_config(p)
    a = pl.run_study(cfg, tmp_path / "local", quiet=True)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        b = pl.run_study(cfg, tmp_path / "dask", scheduler=client, quiet=True)
    assert a["complete"] and b["complete"] and b["tasks_run"] == a["tasks_run"] > 0
    with h5py.File(a["results"], "r") as fa, h5py.File(b["results"], "r") as fb:
        for k in ("err", "n_used", "exhausted", "done", "skipped"):
            np.testing.assert_array_equal(fa[k][...], fb[k][...], err_msg=k)
        assert np.isfinite(fa["err"][...][~fa["skipped"][...][None].repeat(2, 0)]).all()
