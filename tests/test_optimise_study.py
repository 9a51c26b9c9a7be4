"""The placement optimiser study (python -m slicejax.study optimise): the quick configuration
end to end, its table accepted by simulate and plan, resume, and the checked-in guard."""

import json
import subprocess

import numpy as np
import pytest

from slicejax.cli import main as cli_main
from slicejax.cli.study import main
from slicejax.study import optimise as op


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("optimise") / "quick"
    rc = main(["optimise", "--quick", "--out", str(out), "--quiet"])
    assert rc == 0
    return out


def test_quick_study_improves_the_training_objective(quick):
    cfg = op.load_config(op.QUICK_CONFIG)
    cells = op.read_cells(quick)
    assert len(cells) == len(cfg.materials) + 1  # one budget, one a_s: all-material + leave-one-out
    for c in cells.values():
        assert c["feasible"]
        assert c["train_end"] <= c["train_start"]  # never worse than the start on its training set
        e = np.asarray(c["elevations"])
        assert e[0] == 0 and e[-1] == cfg.theta_max and np.all(np.diff(e) >= cfg.min_gap - cfg.resolution)
        if c["left_out"]:
            assert 0 < c["test_mre"] < 100 and 0 < c["test_start_mre"] < 100
    run = json.loads((quick / op.RUN).read_text())
    assert run["fingerprint"] == cfg.fingerprint() and run["commit"] and run["command"][:3] == [
        "python", "-m", "slicejax.study"]
    for name in ("results.md", "table1.csv", "summary.json", "mre_vs_n.png", "elevations.png"):
        assert (quick / name).is_file(), name
    assert "gain %" in (quick / "results.md").read_text()


def test_optimised_table_is_accepted_by_simulate_and_plan(quick, tmp_path, capsys):
    from slicejax.io.tables import table_placement

    table = quick / "table1.csv"
    cells = op.read_cells(quick)
    allc = next(c for c in cells.values() if not c["left_out"])
    pl, _ = table_placement(888, table)
    assert list(pl.elevations) == allc["elevations"] and pl.a_s == allc["a_s"]
    rc = cli_main(["simulate", "--material", "kurt-wood", "--n", "888", "--table", str(table), "--theta-step", "10",
                   "--phi-step", "30", "--json", "--out", str(tmp_path / "run.h5")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    d = json.loads(out)
    assert d["elevations"] == allc["elevations"] and 0 < d["mre_percent"] < 100
    rc = cli_main(["plan", "--n", "888", "--table", str(table), "--no-estimate", "--out", str(tmp_path / "p.json"),
                   "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err


def test_resume_computes_nothing(quick, capsys):
    before = (quick / op.CELLS).read_text()
    rc = main(["optimise", "--quick", "--out", str(quick), "--quiet", "--json"])
    out, _ = capsys.readouterr()
    assert rc == 0
    d = json.loads(out)
    assert d["computed"] == 0 and d["cells"] == 3
    assert (quick / op.CELLS).read_text() == before


def test_another_configuration_is_refused(quick, tmp_path, capsys):
    cfg = tmp_path / "other.toml"
    cfg.write_text(op.QUICK_CONFIG.read_text().replace("steps = 3", "steps = 4"))
    rc = main(["optimise", "--config", str(cfg), "--out", str(quick), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "another configuration" in err and len(err.splitlines()) == 1
    assert err.endswith(f"{quick}: holds cells of another configuration (optimise-quick); pass --restart to "
                        "discard them, or give another --out")


def _git(folder, *args):
    subprocess.run(["git", *args], cwd=folder, check=True, capture_output=True,
                   env={"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t", "HOME": str(folder), "PATH": "/usr/bin:/bin"})


def test_checked_in_results_are_not_rewritten_unless_asked(quick, tmp_path, capsys):
    repo = tmp_path / "repo"
    out = repo / "studies" / "optimise"
    out.mkdir(parents=True)
    for name in (op.CELLS, op.RUN):
        (out / name).write_bytes((quick / name).read_bytes())
    _git(repo, "init", "-q")
    _git(repo, "add", ".")
    _git(repo, "commit", "-qm", "results")
    rc = main(["optimise", "--quick", "--out", str(out), "--report-only"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "checked-in" in err and "--update-checked-in" in err
    assert sorted(p.name for p in out.iterdir()) == [op.CELLS, op.RUN]  # nothing written
    rc = main(["optimise", "--quick", "--out", str(out), "--report-only", "--update-checked-in", "--quiet"])
    assert rc == 0 and (out / "table1.csv").read_text() == (quick / "table1.csv").read_text()


def test_default_output_folder_is_guarded():
    """Without --out the guard looks at studies/optimise (the integrator's checked-in folder)."""
    from slicejax.cli.study import _output_folder, build_parser

    args = build_parser().parse_args(["optimise"])
    assert _output_folder(args)[0].as_posix() == op.DEFAULT_OUT
    args = build_parser().parse_args(["optimise", "--quick"])
    assert _output_folder(args)[0].as_posix() == op.QUICK_OUT


def test_elevations_stay_increasing_under_any_logits():
    import jax.numpy as jnp

    from slicejax.optimise import interior_from_logits, logits_from_interior

    x = interior_from_logits(jnp.array([5.0, -3.0, 0.0, 40.0]), 80.0, 2.0)
    e = np.concatenate([[0], np.asarray(x), [80]])
    assert np.all(np.diff(e) >= 2.0 - 1e-5)
    x0 = jnp.array([14.0, 36.0, 60.0])
    np.testing.assert_allclose(interior_from_logits(logits_from_interior(x0, 80.0, 2.0), 80.0, 2.0), x0, rtol=1e-6)


def test_a_cell_cut_off_while_written_is_computed_again(quick, tmp_path, monkeypatch):
    lines = (quick / op.CELLS).read_text().splitlines()
    (tmp_path / op.CELLS).write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:40])
    (tmp_path / op.RUN).write_bytes((quick / op.RUN).read_bytes())
    assert op.read_cells(tmp_path).keys() == op.read_cells(quick).keys() - {json.loads(lines[-1])["key"]}
    todo = []

    def fake_cell(ctx, b, a, m, note=None):
        todo.append((b, a, m))
        return json.loads(lines[-1])

    monkeypatch.setattr(op, "run_cell", fake_cell)
    assert op.run_study(op.load_config(op.QUICK_CONFIG), tmp_path, quiet=True)["computed"] == 1
    assert todo == [(888, 180.0, "kurt-wood")]  # only the cut-off cell
    text = (tmp_path / op.CELLS).read_text().splitlines()
    assert text[:-1] == lines[:-1] + [lines[-1][:40]]  # finished cells untouched, the cut line ended
    assert json.loads(text[-1])["key"] == json.loads(lines[-1])["key"]
    assert list(op.read_cells(tmp_path)) == [json.loads(x)["key"] for x in lines]


def test_cells_without_run_json_are_refused(quick, tmp_path, capsys):
    """cells.jsonl without run.json: the configuration of its cells is unknown, so none is
    reused (one line, exit status 2, the CLI naming its options); --restart discards them."""
    out = tmp_path / "orphan"
    out.mkdir()
    (out / op.CELLS).write_bytes((quick / op.CELLS).read_bytes())
    with pytest.raises(op.OutFolderError) as e:
        op.run_study(op.load_config(op.QUICK_CONFIG), out, quiet=True)
    assert e.value.advice == "discard" and e.value.facts["out"] == str(out) and "--" not in str(e.value)
    rc = main(["optimise", "--quick", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert f"{out}: holds {op.CELLS} without {op.RUN}" in err and "--restart" in err and "--out" in err
    assert (out / op.CELLS).read_bytes() == (quick / op.CELLS).read_bytes() and not (out / op.RUN).exists()


def test_fingerprints_stay_without_the_new_options(tmp_path):
    """[placement] free, theta_max_range and [algorithm] k_search at their defaults leave the
    configuration's dict (so fingerprints of studies run before them) as it was."""
    cfg = op.load_config(op.QUICK_CONFIG)
    assert cfg.fingerprint() == "92e8c3d54adaad3e"  # the quick configuration's before the options
    assert op.load_config(op.DEFAULT_CONFIG).fingerprint() == "05d79820ff0bf1f2"
    assert not {"free", "theta_max_range", "k_search"} & cfg.to_dict().keys()
    text = op.QUICK_CONFIG.read_text()
    p = tmp_path / "same.toml"
    p.write_text(text.replace("min_step = 0.5", 'min_step = 0.5\nfree = ["elevations"]'))
    assert op.load_config(p).fingerprint() == cfg.fingerprint()
    p.write_text(text.replace("min_step = 0.5", 'min_step = 0.5\nfree = ["phi_0", "elevations"]'))
    other = op.load_config(p)
    assert other.free == ("elevations", "phi_0") and other.fingerprint() != cfg.fingerprint()


@pytest.mark.parametrize("line, word", [('free = ["e_s"]', "free"), ("free = []", "free"),
                                        ("theta_max_range = [82, 88]", "theta_max_range"),
                                        ("k_search = [0, 0.5]", "k_search")])
def test_bad_new_options_are_refused_in_one_line(tmp_path, line, word):
    p = tmp_path / "bad.toml"
    text = op.QUICK_CONFIG.read_text()
    if line.startswith("k_search"):
        p.write_text(text.replace("[budgets]", f"[algorithm]\n{line}\n\n[budgets]"))
    else:
        p.write_text(text.replace("min_step = 0.5", f"min_step = 0.5\n{line}"))
    with pytest.raises(op.OptimiseConfigError, match=word) as e:
        op.load_config(p)
    assert len(str(e.value).splitlines()) == 1


def test_a_cell_with_phi0_theta_max_and_k_free(tmp_path):
    """One all-material cell with every continuous variable free and a k search: the record
    carries phi_0 (in [0, a_s/2)), theta_max in its range and the k kept, and never ends
    worse than its start on the training objective."""
    p = tmp_path / "beyond.toml"
    text = op.QUICK_CONFIG.read_text().replace(
        "min_step = 0.5", 'min_step = 0.5\nfree = ["elevations", "phi_0", "theta_max"]\ntheta_max_range = [74, 86]')
    p.write_text(text.replace("[budgets]", "[algorithm]\nk_search = [0.7]\n\n[budgets]"))
    cfg = op.load_config(p)
    rec = op.run_cell(op._Context(cfg), 888, 180.0, "")
    assert rec["feasible"] and rec["train_end"] <= rec["train_start"]
    assert 0 <= rec["phi_0"] < 90 and 74 < rec["elevations"][-1] < 86
    assert rec["k"] in (0.9, 0.7) and set(rec["k_tried"]) == {"0.9", "0.7"}
    assert len(rec["rounds"]) >= 1 and "phi_0" in rec["rounds"][0]


def test_a_free_theta_max_stays_above_held_elevations(tmp_path, monkeypatch):
    """free = ["theta_max"] alone: the bounds a cell minimises in start above its last
    interior elevation + min_gap."""
    p = tmp_path / "top.toml"
    text = op.QUICK_CONFIG.read_text().replace("min_gap = 2.0", "min_gap = 20.0")
    p.write_text(text.replace("min_step = 0.5", 'min_step = 0.5\nfree = ["theta_max"]'))
    cfg = op.load_config(p)
    from slicejax import optimise

    seen = []

    def fake(po, batch, w, bounds, **kw):
        seen.append(float(bounds.lo))
        return {"theta_max": po.elev0[-1]}, 0

    monkeypatch.setattr(optimise, "minimise_placement", fake)
    rec = op.run_cell(op._Context(cfg), 888, 180.0, "")
    assert rec["feasible"] and seen
    assert seen[0] == rec["start_elevations"][-2] + cfg.min_gap > cfg.theta_max_range[0]


def test_a_placement_below_the_grids_theta_max_is_scored_by_the_grid_kernel():
    """A free theta_max below the grid's: the score is the grid kernel's, which gives grid
    thetas above theta_max the value at theta_max as the pointwise formula does."""
    from slicejax import pipeline
    from slicejax.reconstruct import reconstruct_points

    cfg = op.load_config(op.QUICK_CONFIG)
    ctx = op._Context(cfg)
    pl = op._placement(cfg, [0, 20, 45, 74], 180.0, 10.0)
    assert pl.theta_max == 74 < cfg.grid().theta_max
    got = op._score(ctx, pl, 888, "kurt-wood", cfg.k)
    s, tf = op._acquire(ctx, pl, 888, "kurt-wood", cfg.k)
    g = cfg.grid()
    ti, tv, pi, pv = np.meshgrid(g.theta, g.theta, g.phi, g.phi, indexing="ij")
    dirs = np.stack([ti, pi, tv, pv], -1).reshape(-1, 4).astype(np.float64)
    rec = reconstruct_points(pipeline.structure_for(pl), s.measured, s.values, dirs, cfg.interp, tf)
    ref = np.asarray(ctx.ref("kurt-wood"), np.float64).reshape(-1, 3)
    ok = ref > 0
    want = 100.0 * np.sum(np.abs(rec - ref)[ok] / ref[ok]) / ok.sum()
    np.testing.assert_allclose(got, want, rtol=2e-4)


def test_a_rotation_found_goes_into_the_table(tmp_path):
    """table1.csv gains a phi_0 column when a cell found a rotation; the table reads back."""
    from slicejax.io.tables import table_placement

    cfg = op.load_config(op.QUICK_CONFIG)
    base = {"budget": 888, "a_s": 180.0, "table_a_s": 180.0, "start_elevations": [0, 16, 32, 48, 64, 80],
            "feasible": True, "elevations": [0, 20, 45, 80], "phi_0": 10.0}
    cells = [{**base, "key": op._cell_key(888, 180.0, m), "left_out": m, "test_start_mre": 5.0, "test_mre": 4.0}
             for m in cfg.materials] + [{**base, "key": op._cell_key(888, 180.0, ""), "left_out": ""}]
    (tmp_path / op.CELLS).write_text("".join(json.dumps(c) + "\n" for c in cells))
    op.write_report(cfg, tmp_path)
    assert (tmp_path / "table1.csv").read_text().splitlines()[0] == "n_max,e_s,a_s,elevations,phi_0"
    pl, _ = table_placement(888, tmp_path / "table1.csv")
    assert pl.phi_0 == 10.0 and list(pl.elevations) == [0, 20, 45, 80]


def _numbers(cells: dict) -> dict:
    """The cells without what differs between runs of the same numbers (time, commit)."""
    return {k: {f: v for f, v in c.items() if f not in ("seconds", "commit")} for k, c in cells.items()}


@pytest.mark.slow  # the whole quick study twice; the framework test covers Dask in the default suite
def test_a_dask_cluster_gives_the_in_process_cells(quick, tmp_path):
    """The quick study's cells on a 2-worker dask.distributed LocalCluster equal those
    computed in-process, bit for bit."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl, \
            distributed.Client(cl) as client:
        res = op.run_study(op.load_config(op.QUICK_CONFIG), tmp_path, quiet=True, scheduler=client)
    assert res == {"computed": 3, "cells": 3}
    assert _numbers(op.read_cells(tmp_path)) == _numbers(op.read_cells(quick))
