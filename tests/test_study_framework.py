"""The study framework (slicejax.study.framework): a toy study resumed from its journal, on
Dask as in-process, and the acquisition study's journal resumed after an interruption."""

from __future__ import annotations

import csv
import json
from typing import NamedTuple

import pytest

from slicejax.cli.study import main
from slicejax.io.study_store import Journal, read_journal, read_placement
from slicejax.study import acquisition
from slicejax.study import framework as fw


class Sq(NamedTuple):
    i: int

    @property
    def key(self):
        return self.i


def square(t: Sq) -> dict:
    return {"i": t.i, "sq": t.i * t.i}


def _study(n=6):
    return fw.Study(name="toy", fingerprint=fw.fingerprint({"n": n}), tasks=[Sq(i) for i in range(n)],
                    compute=square, unit="squares")


def _store(path, study):
    return fw.JournalStore(path, lambda r: r.get("config") == study.fingerprint, lambda r: r["i"],
                           stamp={"config": study.fingerprint})


def test_journal_store_resumes_and_computes_only_what_is_missing(tmp_path):
    path = tmp_path / "toy.jsonl"
    st = _study()
    first = fw.run(st, _store(path, st), quiet=True, stop_after=2)
    assert (first.tasks_run, first.tasks_left) == (2, 2)
    with open(path, "a") as f:  # a kill in the middle of a line, and a record of another configuration
        f.write(json.dumps({"i": 5, "sq": 0, "config": "other"}) + "\n" + '{"i": 4, "sq"')
    seen = []
    again = fw.run(st, _store(path, st), quiet=True, on_result=lambda t, r: seen.append(t.i))
    assert again.tasks_run == 4 and seen == [2, 3, 4, 5]
    recs = read_journal(path, lambda r: r.get("config") == st.fingerprint)
    assert sorted(r["i"] for r in recs) == list(range(6)) and all(r["sq"] == r["i"] ** 2 for r in recs)
    assert fw.run(st, _store(path, st), quiet=True).tasks_run == 0


def test_executors_release_compiled_programs_after_every_task(tmp_path, monkeypatch):
    from slicejax.io import compiled

    calls = []
    monkeypatch.setattr(compiled, "release_compiled", lambda: calls.append(1) or False)
    st = _study(4)
    fw.run(st, _store(tmp_path / "toy.jsonl", st), quiet=True)
    assert len(calls) == 4
    assert fw._timed(square, Sq(3))[0] == {"i": 3, "sq": 9} and len(calls) == 5  # what a Dask worker runs


def test_dask_executor_gives_the_in_process_results(tmp_path):
    distributed = pytest.importorskip("distributed")
    st = _study(5)
    local = _store(tmp_path / "a.jsonl", st)
    fw.run(st, local, quiet=True)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        remote = _store(tmp_path / "b.jsonl", st)
        s = fw.run(st, remote, fw.executor(client), quiet=True)
    assert s.tasks_run == 5
    assert sorted(map(json.dumps, local.records)) == sorted(map(json.dumps, remote.records))


def test_stores_name_the_bad_file(tmp_path):
    from slicejax.errors import FormatError

    (tmp_path / "results.h5").write_bytes(b"not hdf5")
    with pytest.raises(FormatError, match="not a placement-study results file"):
        read_placement(tmp_path)
    with Journal(tmp_path / "j.jsonl") as j:
        j.put({"a": 1})
    assert read_journal(tmp_path / "j.jsonl") == [{"a": 1}]


def _fake_rows(table, task, x64=None, stop_at=None):
    if stop_at is not None and (task.material, task.n) == stop_at:
        raise KeyboardInterrupt
    return [{"material": task.material, "n": task.n, "e_s": 14.0, "a_s": 36.0, "method": task.method,
             "interp": i, "mre_percent": round(task.n / 100 + len(i) + len(task.transform), 4), "left_out": 0,
             **({"transform": task.transform} if task.transform != "none" else {})} for i in task.interps]


def test_acquisition_resumes_from_its_journal(tmp_path, monkeypatch, capsys):
    """results.csv after an interruption and a rerun equals an uninterrupted run's, and the
    rerun computes only the rows the journal lacks (the acquisitions themselves are faked)."""
    argv = ["acquisition", "--materials", "kurt-purple-satin", "kurt-red-velvet", "--n", "2211", "4035",
            "--methods", "slices", "--transforms", "none", "log:1e-4"]
    monkeypatch.setattr(acquisition, "compute_rows", _fake_rows)
    assert main(argv + ["--out", str(tmp_path / "whole")]) == 0
    calls = []

    def stopping(table, task, x64=None):
        calls.append(task)
        return _fake_rows(table, task, stop_at=("kurt-red-velvet", 2211))

    monkeypatch.setattr(acquisition, "compute_rows", stopping)
    assert main(argv + ["--out", str(tmp_path / "cut")]) == 130
    assert not (tmp_path / "cut" / "results.csv").exists() and len(calls) == 5
    calls.clear()
    monkeypatch.setattr(acquisition, "compute_rows", lambda table, task, x64=None: calls.append(task) or
                        _fake_rows(table, task))
    assert main(argv + ["--out", str(tmp_path / "cut")]) == 0
    assert [(t.material, t.n) for t in calls] == [("kurt-red-velvet", 2211)] * 2 + [("kurt-red-velvet", 4035)] * 2
    whole, cut = ((tmp_path / d / "results.csv").read_text() for d in ("whole", "cut"))
    assert whole == cut
    rows = list(csv.DictReader(whole.splitlines()))
    assert len(rows) == 16 and rows[0]["transform"] == "none" and rows[2]["transform"] == "log:1e-4"
    md = (tmp_path / "cut" / "results.md").read_text()
    assert "## n = 4035" in md and "| kurt-red-velvet |" in md
