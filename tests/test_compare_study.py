"""``python -m slicejax.study compare``: configuration, headline arithmetic, and an end to end
run on a two-material configuration."""

import json
import math

import pytest

from slicejax.cli.study import main
from slicejax.study import compare


def _write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


TWO = """
name = "two"
[materials]
names = ["kurt-red-velvet", "kurt-fabric-beige-linen"]
[budgets]
table = [2, 3]
curve = [1, 2, 3]
reference_n = 561
[evaluation]
theta_step = 10.0
phi_step = 30.0
[render]
materials = ["kurt-red-velvet"]
scheme = 2
size = 16
"""


def test_default_config_loads():
    cfg = compare.load_config(compare.DEFAULT_CONFIG)
    assert cfg.table_schemes == (14, 19) and cfg.reference_n == 8911
    assert all(m.startswith("kurt-") for m in cfg.materials) and len(cfg.materials) >= 10
    assert set(cfg.methods) == set(compare.METHODS)


@pytest.mark.parametrize("text, msg", [
    (TWO + "\n[extra]\nx = 1\n", "unknown key"),
    (TWO.replace("table = [2, 3]", "table = [2, 31]"), "scheme 31 does not exist"),
    (TWO.replace('"kurt-red-velvet", ', '"no-such", '), "'no-such' is not in the library"),
    (TWO.replace("reference_n = 561", "reference_n = 560"), "reference_n = 560"),
    (TWO.replace("theta_step = 10.0", "theta_step = 7.0"), "theta_step = 7"),
    (TWO + "\n[slices]\nk = 0\n", "[slices] k = 0.0 must be in (0, 1]"),
    (TWO + "\n[slices]\np1 = 0\np2 = 0\n", "[slices] p1 + p2 = 0 must be in 1..100"),
])
def test_bad_config_one_line_exit_2(tmp_path, capsys, text, msg):
    rc = main(["compare", "--config", str(_write(tmp_path, text)), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1


def _cells(kind="simulated"):
    """Synthetic cells: slices MRE = 10 * (561/n), baselines a power law above it."""
    cells = []
    for mat in ("a", "b"):
        for k, n in ((1, 435), (2, 561), (3, 703)):
            for meth, scale in (("slices", 1.0), ("ref2", 1.5), ("barycentric", 4.0), ("rbf", 2.0)):
                cells.append({"material": mat, "kind": kind, "method": meth, "scheme": k, "n": n,
                              "mre_percent": 10.0 * scale * (561 / n) ** (2.0 if meth == "rbf" else 1.0)})
    return cells


def test_summary_ratios_and_samples_to_match(tmp_path):
    cfg = compare.load_config(_write(tmp_path, TWO))
    s = compare.summarize(cfg, _cells())
    r = s["mean_mre_ratio"]["simulated"]["barycentric/slices"]
    assert r["ratio_of_means"] == pytest.approx(4.0) and r["mean_of_ratios"] == pytest.approx(4.0)
    assert r["cases"] == 6
    assert "measured" not in s["mean_mre_ratio"]
    # rbf: 20 (561/n)^2 reaches 10 at n = 561 sqrt(2) = 793 > 703: not reached within budgets
    assert s["samples_to_match"]["a"]["rbf"]["reached"] is False
    # ref2: 15 * 561/n = 10 at n = 841.5 > 703: not reached either; slices' own target at 561
    assert s["samples_to_match"]["a"]["slices_mre_percent"] == pytest.approx(10.0)
    cells = _cells()
    for c in cells:  # make rbf reach the target between 561 and 703: 12 (561/n)^2 = 10
        if c["method"] == "rbf":
            c["mre_percent"] *= 0.6
    s = compare.summarize(cfg, cells)
    m = s["samples_to_match"]["a"]["rbf"]
    # log-log interpolation of a power law is exact: n* = 561 sqrt(1.2)
    assert m["reached"] and m["n"] == pytest.approx(561 * math.sqrt(1.2), rel=1e-9)
    assert s["samples_ratio"]["all"]["rbf"]["median"] == pytest.approx(math.sqrt(1.2), rel=1e-9)


def test_cell_fingerprints_per_method(tmp_path):
    """A cell is recomputed only when what it depends on changes."""
    a = compare.load_config(_write(tmp_path, TWO))
    one = TWO.replace('names = ["kurt-red-velvet", "kurt-fabric-beige-linen"]', 'names = ["kurt-red-velvet"]')
    b = compare.load_config(_write(tmp_path, one + "[slices]\ninterp = 'linear'\n", "b.toml"))
    c = compare.load_config(_write(tmp_path, TWO.replace("phi_step = 30.0", "phi_step = 15.0"), "c2.toml"))
    same = {m for m in compare.METHODS if a.fingerprint(m) == b.fingerprint(m)}
    assert same == {"barycentric", "rbf"}  # materials differ (irrelevant), interp differs (slices, ref2)
    assert all(a.fingerprint(m) != c.fingerprint(m) for m in compare.METHODS)  # the grid: every method
    assert len({a.fingerprint(m) for m in compare.METHODS}) == 4


def test_compare_end_to_end_two_materials(tmp_path, monkeypatch, capsys):
    """The whole study on two Kurt materials, a coarse grid and three small budgets (about 45 s
    on an idle 2-core machine, most of it compiling the sampler once per budget and placement):
    in the default suite."""
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    argv = ["compare", "--config", str(_write(tmp_path, TWO)), "--out", str(out), "--json"]
    assert main(argv) == 0
    d = json.loads(capsys.readouterr().out)
    for f in ("table2.md", "table2.csv", "results.csv", "fig8.png", "fig9.png", "summary.json",
              "fig10_kurt-red-velvet.png", "fig10_kurt-red-velvet.json"):
        assert (out / f).is_file(), f
    s = json.loads((out / "summary.json").read_text())
    assert s["commit"] and s["command"].startswith("python -m slicejax.study compare")
    cells = [json.loads(x) for x in (out / "cells.jsonl").read_text().splitlines()]
    assert len(cells) == 2 * 3 * 4 and all(math.isfinite(c["mre_percent"]) for c in cells)
    assert set(d["mean_mre_ratio"]["simulated"]) == {"ref2/slices", "barycentric/slices", "rbf/slices"}
    table = (out / "table2.md").read_text()
    assert table.count("| 561 |") == 2 and table.count("| 703 |") == 2
    scores = json.loads((out / "fig10_kurt-red-velvet.json").read_text())
    assert all(scores[m]["psnr_db"] > 20 for m in ("barycentric", "rbf", "slices"))
    # a rerun reuses every cell
    assert main(argv) == 0
    assert len((out / "cells.jsonl").read_text().splitlines()) == len(cells)
    # another interpolation along slices recomputes the slices and Ref. [2] cells only
    argv[2] = str(_write(tmp_path, TWO + "[slices]\ninterp = 'linear'\n", "linear.toml"))
    assert main(argv) == 0
    new = [json.loads(x) for x in (out / "cells.jsonl").read_text().splitlines()][len(cells):]
    assert len(new) == 2 * 3 * 2 and {c["method"] for c in new} == {"slices", "ref2"}
    # reports and renders alone compute no cell
    n_lines = len((out / "cells.jsonl").read_text().splitlines())
    (out / "table2.md").unlink()
    (out / "fig10_kurt-red-velvet.png").unlink()
    assert main(argv[:5] + ["--report-only"]) == 0 and (out / "table2.md").is_file()
    assert main(argv[:5] + ["--renders-only"]) == 0 and (out / "fig10_kurt-red-velvet.png").is_file()
    assert len((out / "cells.jsonl").read_text().splitlines()) == n_lines


@pytest.mark.parametrize("text, msg", [
    ("schemes = 14", "[tuning] schemes"),
    ("schemes = [2]\ntheta_step = \"x\"", "[tuning] theta_step"),
    ("schemes = [2]\ntransform = \"none\"", "[tuning] transform"),
    ("schemes = [2]\ntransform = [\"log:5000\"]", "rel"),
    ("schemes = [2]\nfolds = 1", "folds"),
    ("schemes = [9]", "subset"),
])
def test_bad_tuning_section_is_one_line_exit_2(tmp_path, capsys, text, msg):
    p = _write(tmp_path, TWO + "[tuning]\n" + text + "\n")
    rc = main(["compare", "--config", str(p), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1


def test_folds_keep_rotated_variants_with_their_base():
    from slicejax.study.tuning import folds_of

    names = ["kurt-a", "kurt-a-rot30", "kurt-b", "kurt-c", "kurt-c-rot67.5", "kurt-d"]
    f = folds_of(names)
    assert f["kurt-a"] == f["kurt-a-rot30"] and f["kurt-c"] == f["kurt-c-rot67.5"]
    assert sorted(set(f.values())) == [0, 1]


def test_tuned_settings_come_from_the_other_fold(tmp_path):
    """A material's setting is the best of its candidates on the *other* fold: give the
    candidates scores that differ per fold and check each fold gets the other's winner."""
    from slicejax.study import tuning

    cfg = compare.load_config(_write(tmp_path, TWO + "[tuning]\nschemes = [2]\ntransform = [\"none\", \"log:1e-4\"]\n"
                                     "interp = [\"pchip\"]\n"))
    kinds = {"kurt-red-velvet": "simulated", "kurt-fabric-beige-linen": "simulated"}
    fold = tuning.folds_of(sorted(kinds))
    cells = []
    for m in kinds:
        for s in tuning.settings("slices", cfg.tuning):
            good = (s["transform"] == "log") == (fold[m] == 0)  # fold 0 likes log, fold 1 none
            cells.append({"material": m, "method": "slices", "scheme": 2, "setting": tuning.setting_key(s),
                          "mre_percent": 1.0 if good else 2.0})
    ch = tuning.choose(cfg, cells, kinds)["simulated"]
    assert ch[1]["slices"]["setting"]["transform"] == "log"  # chosen on fold 0
    assert ch[0]["slices"]["setting"]["transform"] == "none"  # chosen on fold 1
