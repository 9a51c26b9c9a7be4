"""Progress reporting (slicejax.io.progress) and what the fit reports through it: the line
format off a terminal and its rate limit, the fit's termination reasons, its early stop once
starts agree, and stdout staying clean under --json."""

import io
import json
import re

import numpy as np
import pytest

from slicejax.cli import main
from slicejax.fit import _fit as F
from slicejax.io.progress import Progress, step

LINE = re.compile(r"^job: \d+/\d+ cells \(\d+ %\), \d\d:\d\d elapsed, ETA (\d\d:\d\d|\?)(, .*)?$")


def test_non_tty_lines_have_one_format():
    out = io.StringIO()
    with Progress("job", 4, unit="cells", interval=0, file=out) as p:
        for _ in range(4):
            p.update()
        p.note("last")
    lines = out.getvalue().splitlines()
    assert lines and all(LINE.match(s) for s in lines), lines
    assert lines[0].startswith("job: 1/4 cells (25 %)")
    assert lines[-1].startswith("job: 4/4 cells (100 %)")
    assert "\r" not in out.getvalue()


def test_non_tty_lines_are_rate_limited():
    out = io.StringIO()
    with Progress("job", 1000, unit="cells", interval=3600, file=out) as p:
        for _ in range(999):
            p.update()
    # nothing within the interval; the close prints the final state once
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("job: 999/1000 cells"), lines


def test_quiet_prints_nothing_and_step_times_a_job():
    out = io.StringIO()
    with Progress("job", 3, quiet=True, file=out) as p:
        p.update(3)
        p.write("a line")
    assert out.getvalue() == ""
    with step("prepare", file=out) as note:
        note("3 files")
    first, last = out.getvalue().splitlines()
    assert first == "prepare ..." and re.match(r"^prepare: done, \d\d:\d\d elapsed, 3 files$", last)


def _fake_solve(final_losses):
    """A stand-in for the LM solve: every start converges at once to its given loss, so the
    early-stop logic is tested without compiling a solve."""
    calls = []

    def solve(layout, data, z, max_steps, rtol, atol):
        calls.append(len(z))
        idx = np.rint(z[:, 0] * 1000).astype(int)  # each start's index, smuggled in z
        return z, np.asarray([final_losses[i] for i in idx], float), np.full(len(z), 5), np.ones(len(z), bool)

    return solve, calls


def _stub_fit(monkeypatch, solve):
    """Tiny data, starts numbered 0, 1, ... in z, the LM solve replaced by `solve`."""
    monkeypatch.setattr(F, "solve", solve)
    monkeypatch.setattr(F, "initial_points",
                        lambda layout, data, s, seed: np.tile(np.arange(s)[:, None] / 1000, (1, layout.size)))
    # the fit's tail (covariance, MRE) runs on whatever start won; its covariance is stubbed
    monkeypatch.setattr(F, "linearised_covariance", lambda layout, x, data: (np.eye(len(x)), None))
    d = np.array([[10.0, 0, 20, 180], [30, 0, 40, 180], [50, 0, 10, 90]])
    return F.prepare_data(d, np.full((3, 3), 0.1))


@pytest.mark.parametrize("max_steps, termination", [(80, "max_steps"), (400, "loss_stalled")])
def test_a_stall_at_the_step_cap_is_not_converged(monkeypatch, max_steps, termination):
    def solve(layout, data, z, steps, rtol, atol):  # never meets the tolerance, loss flat
        return z, np.full(len(z), 2.0), np.full(len(z), steps), np.zeros(len(z), bool)

    data = _stub_fit(monkeypatch, solve)
    res = F.fit_prepared(F.layout_for("ward"), data, starts=2, max_steps=max_steps, explore_steps=40)
    # the second round stalls: at the cap (80) that is the cap, below it a stall
    assert res.iterations == 80 and res.termination == termination
    assert res.converged == (termination == "loss_stalled")


@pytest.mark.parametrize("agree, run", [(3, 6), (2, 4), (0, 8)])
def test_fit_stops_once_k_starts_agree(monkeypatch, agree, run):
    losses = [1.0, 2.0, 1.00001, 3.0, 1.00002, 1.0, 1.0, 1.0]  # agreeing: 0, 2, 4, 5, ...
    solve, calls = _fake_solve(losses)
    data = _stub_fit(monkeypatch, solve)
    events = []
    res = F.fit_prepared(F.layout_for("ward"), data, starts=8, agree=agree, progress=events.append)
    assert res.starts_run == run and len(res.start_losses) == run
    assert res.stopped_early == (run < 8)
    if agree:
        assert res.starts_agreeing >= agree and all(c == agree for c in calls)
    starts = [e for e in events if e["event"] == "start"]
    assert [e["index"] for e in starts] == list(range(run))
    assert all(e["termination"] == "tolerance" for e in starts)
    assert events[-1] == {"event": "done", "starts_run": run, "starts": 8, "starts_agreeing": res.starts_agreeing,
                          "stopped_early": run < 8}
    assert res.to_dict()["starts_run"] == run and res.to_dict()["starts"] == 8


def test_fit_at_the_step_cap_says_so_and_json_keeps_stdout_clean(tmp_path, capsys):
    out = tmp_path / "fit.h5"
    rc = main(["fit", "--model", "ward", "--material", "ward-ivory-plastic", "--points", "300", "--holdout", "0",
               "--starts", "2", "--max-steps", "2", "--agree", "0", "--out", str(out), "--json"])
    cap = capsys.readouterr()
    assert rc == 0
    o = json.loads(cap.out)  # stdout is the JSON document and nothing else
    assert o["termination"] == "max_steps" and o["converged"] is False
    assert o["starts_run"] == 2 and o["starts_agreeing"] >= 1
    err = cap.err
    assert "step cap reached (2 steps)" in err and "converged" not in err
    assert re.search(r"start 0: loss \S+, 2 steps, step cap reached", err)
    assert re.search(r"fit: 2/2 starts \(100 %\), \d\d:\d\d elapsed, ETA", err)
    import h5py

    with h5py.File(out) as f:
        assert int(f.attrs["starts_run"]) == 2 and "starts_agreeing" in f.attrs


def test_emcee_progress_callback_keeps_the_chain():
    from slicejax.fit.mcmc import PROGRESS_EVERY, run_ensemble

    def log_prob(x):
        return -0.5 * np.sum(x * x, axis=1)

    p0 = np.random.default_rng(0).standard_normal((8, 2))
    calls = []
    n = 2 * PROGRESS_EVERY + 7
    with_cb = run_ensemble(log_prob, p0, n, seed=3, progress=lambda done, total: calls.append((done, total)))
    plain = run_ensemble(log_prob, p0, n, seed=3)
    np.testing.assert_array_equal(with_cb.get_chain(), plain.get_chain())
    assert calls == [(PROGRESS_EVERY, n), (2 * PROGRESS_EVERY, n), (n, n)]
