"""Placement-table rows whose elevations end below 80: the row's last elevation is its
theta_max (uniform rows keep the theta_max they are given), end to end through the CLI."""

import json

import pytest

from slicejax.cli import main
from slicejax.io.tables import TableError, table_placement


@pytest.fixture
def table(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("n_max,e_s,a_s,elevations\n"
                 "1000,20,180,\n"
                 "inf,,60,0 12 26 40 53 64.5 75.85\n")
    return p


def test_a_row_with_elevations_takes_theta_max_from_its_last_one(table):
    pl, _ = table_placement(2000, table)
    assert pl.theta_max == 75.85 and list(pl.elevations)[-1] == 75.85
    uni, _ = table_placement(700, table, theta_max=70.0)
    assert (uni.e_s, uni.a_s, uni.theta_max) == (20, 180, 70.0)


def test_a_row_with_elevations_still_checks_them(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("n_max,e_s,a_s,elevations\ninf,,60,0 30 20 75.85\n")
    with pytest.raises(TableError, match="the row for n = 500"):
        table_placement(500, p)


def test_simulate_and_plan_take_such_a_row(capsys, tmp_path, table):
    rc = main(["simulate", "--material", "kurt-red-velvet", "--n", "2000", "--table", str(table),
               "--theta-step", "10", "--phi-step", "30", "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    d = json.loads(out)
    assert d["theta_max"] == 75.85 and d["a_s"] == 60 and 0 < d["mre_percent"] < 100
    plan = tmp_path / "plan.json"
    rc = main(["plan", "--n", "2000", "--table", str(table), "--out", str(plan)])
    _, err = capsys.readouterr()
    assert rc == 0, err
    rc = main(["plan", "--show", str(plan)])
    out, err = capsys.readouterr()
    assert rc == 0 and "theta_max=75.85" in out + err
