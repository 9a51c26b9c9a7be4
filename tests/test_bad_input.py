"""Bad input to every command: exit status 2, exactly one line on stderr (no traceback, at
most 300 characters) and no file written or changed.

Every case runs in-process on one folder of fixtures (a real small RUN.h5 and BRDF.h5 and
corrupted copies, broken .bsdf, CSV and TOML files); the folder's files, with their sizes,
mtimes and hashes, are compared before and after. Cases whose handling lives in the runner
(journal, acquire, emulator, TCP) are in RUNNER_CASES.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
from pathlib import Path

import h5py
import numpy as np
import pytest

from slicejax import cli
from slicejax.cli import study as study_cli

ROOT = Path(__file__).resolve().parents[1]
MATERIAL = "kurt-purple-satin"
SMALL = ["--e-s", "20", "--a-s", "90"]  # n0 = 305, 105697 reachable samples
GRID = ["--theta-step", "10", "--phi-step", "30"]

# --------------------------------------------------------------------------- fixtures


def _tensor_file(path: Path, fields: dict[str, np.ndarray]) -> None:
    """A Mitsuba tensor_file (the layout slicejax.io.bsdf reads)."""
    codes = {np.dtype("u1"): 1, np.dtype("f4"): 10}
    header = b"tensor_file\x00" + struct.pack("<BBI", 1, 0, len(fields))
    size = len(header) + sum(2 + len(k) + 2 + 1 + 8 + 8 * v.ndim for k, v in fields.items())
    body, heads, offset = b"", b"", size
    for k, v in fields.items():
        heads += struct.pack("<H", len(k)) + k.encode() + struct.pack("<HBQ", v.ndim, codes[v.dtype], offset)
        heads += struct.pack(f"<{v.ndim}Q", *v.shape)
        body += v.tobytes()
        offset += v.nbytes
    path.write_bytes(header + heads + body)


def _bsdf_fields() -> dict[str, np.ndarray]:
    f4 = np.float32
    return {"theta_i": np.linspace(0, 1.4, 4, dtype=f4), "phi_i": np.zeros(1, f4),
            "ndf": np.ones((2, 8), f4), "sigma": np.ones((2, 8), f4), "vndf": np.ones((1, 4, 8, 8), f4),
            "rgb": np.full((1, 4, 3, 8, 8), 0.1, f4), "jacobian": np.ones(1, np.uint8)}


def _edit(src: Path, dst: Path, fn) -> None:
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        fn(f)


def _set(key, value):
    def fn(f):
        f.attrs[key] = value
    return fn


def _del_attr(key):
    def fn(f):
        del f.attrs[key]
    return fn


@pytest.fixture(scope="module")
def D(tmp_path_factory) -> Path:
    """The fixture folder: every input file of the cases, and where outputs would go."""
    d = tmp_path_factory.mktemp("bad")
    run, brdf = d / "run.h5", d / "brdf.h5"
    assert cli.main(["simulate", "--material", MATERIAL, "--n", "400", *SMALL, "--no-mre",
                     "--out", str(run)]) == 0
    assert cli.main(["reconstruct", str(run), "--out", str(brdf), *GRID]) == 0

    def values(fn):
        def edit(f):
            v = f["samples/values"][...]
            fn(v)
            f["samples/values"][...] = v
        return edit

    def dirs_inf(f):
        a = f["samples/directions"][...]
        a[7, 2] = np.inf
        f["samples/directions"][...] = a

    placement = {"e_s": 20.0, "a_s": 90.0, "theta_max": 80.0, "min_step": 0.5, "hv": True}
    _edit(run, d / "run_nan.h5", values(lambda v: v.__setitem__((3, 1), np.nan)))
    _edit(run, d / "run_neg.h5", values(lambda v: v.__setitem__((5, 0), -0.25)))
    _edit(run, d / "run_inf_dirs.h5", dirs_inf)
    _edit(run, d / "run_no_placement.h5", _del_attr("placement"))
    _edit(run, d / "run_placement_json.h5", _set("placement", "{e_s: 20,"))
    _edit(run, d / "run_placement_int.h5", _set("placement", 5))
    _edit(run, d / "run_placement_list.h5", _set("placement", "[1, 2]"))
    _edit(run, d / "run_e_s0.h5", _set("placement", json.dumps({**placement, "e_s": 0})))
    _edit(run, d / "run_placement_key.h5", _set("placement", json.dumps({**placement, "bogus": 1})))
    _edit(run, d / "run_format.h5", _set("format", "something-else"))
    _edit(run, d / "run_version_str.h5", _set("format_version", "one"))
    _edit(run, d / "run_version_2.h5", _set("format_version", 2))
    _edit(run, d / "run_interp.h5", _set("interp", "bogus"))
    shutil.copy(d / "run_nan.h5", d / "journal_nan.h5")  # the journal case's own: resuming may change it

    def no_values(f):
        del f["samples/values"]

    def short_values(f):
        n = f["samples/values"].shape[0]
        del f["samples/values"]
        f["samples/values"] = np.ones((n, 2))

    def text_values(f):
        n = f["samples/values"].shape[0]
        del f["samples/values"]
        f["samples/values"] = np.array([b"x"] * n * 3).reshape(n, 3)

    _edit(run, d / "run_no_values.h5", no_values)
    _edit(run, d / "run_short_values.h5", short_values)
    _edit(run, d / "run_text_values.h5", text_values)
    (d / "run_truncated.h5").write_bytes(run.read_bytes()[: run.stat().st_size // 2])
    (d / "run_empty.h5").write_bytes(b"")
    (d / "run_dir.h5").mkdir()

    def brdf_values(fn):
        def edit(f):
            a = f["brdf"][...]
            fn(a)
            f["brdf"][...] = a
        return edit

    def brdf_nan(a):
        a[:, :, :, :, 1] = np.nan  # every node: a fit's sampled points meet one

    def brdf_neg(a):
        a[:, :, :, :, 2] = -1.0

    def brdf_reshape(f):
        del f["brdf"]
        f["brdf"] = np.ones((2, 2, 2, 2, 3), np.float32)

    def brdf_no_ds(f):
        del f["brdf"]

    grid = {"theta_step": 10.0, "phi_step": 30.0, "theta_max": 80.0}
    _edit(brdf, d / "brdf_nan.h5", brdf_values(brdf_nan))
    _edit(brdf, d / "brdf_neg.h5", brdf_values(brdf_neg))
    _edit(brdf, d / "brdf_no_grid.h5", _del_attr("grid"))
    _edit(brdf, d / "brdf_grid_json.h5", _set("grid", "{theta_step: 10"))
    _edit(brdf, d / "brdf_grid_str.h5", _set("grid", "ten degrees"))
    _edit(brdf, d / "brdf_grid_key.h5", _set("grid", json.dumps({**grid, "bogus": 1})))
    _edit(brdf, d / "brdf_grid_zero.h5", _set("grid", json.dumps({**grid, "theta_step": 0})))
    _edit(brdf, d / "brdf_grid_other.h5", _set("grid", json.dumps({**grid, "theta_step": 20.0})))
    _edit(brdf, d / "brdf_shape.h5", brdf_reshape)
    _edit(brdf, d / "brdf_no_ds.h5", brdf_no_ds)
    (d / "brdf_truncated.h5").write_bytes(brdf.read_bytes()[:2048])

    fields = _bsdf_fields()
    for name, field, idx, value in (("nan", "rgb", (0, 1, 2, 3, 4), np.nan), ("inf", "theta_i", (2,), np.inf),
                                    ("neg", "ndf", (1, 3), -1.0), ("vndf_nan", "vndf", (0, 0, 0, 0), np.nan)):
        f = {k: v.copy() for k, v in fields.items()}
        f[field][idx] = value
        _tensor_file(d / f"{name}_rgb.bsdf", f)
    f = dict(fields)
    f["rgb"] = fields["rgb"].astype(np.float32)
    _tensor_file(d / "full_rgb.bsdf", f)
    (d / "truncated_rgb.bsdf").write_bytes((d / "full_rgb.bsdf").read_bytes()[:-100])
    (d / "magic_rgb.bsdf").write_bytes(b"not a tensor file at all")

    csvs = {
        "utf8.csv": b"theta_i,phi_i,theta_v,phi_v\n10,0,\xff\xfe,0\n",
        "oneline.csv": b"this is not a direction file\n",
        "empty.csv": b"",
        "header_only.csv": b"theta_i,phi_i,theta_v,phi_v\n",
        "comments.csv": b"# nothing here\n# or here\n",
        "three.csv": b"10,0,20\n",
        "five.csv": b"10,0,20,0,5\n",
        "words.csv": b"10,0,20,0\nten,0,20,0\n",
        "partial_header.csv": b"10,0,x,0\n",
        "nan.csv": b"10,0,20,0\nnan,0,20,0\n",
        "inf.csv": b"10,0,inf,0\n",
        "theta95.csv": b"10,0,95,0\n",
        "theta_neg.csv": b"-1,0,20,0\n",
        "good.csv": b"10,0,20,180\n",
    }
    for k, v in csvs.items():
        (d / k).write_bytes(v)
    (d / "dirs_dir.csv").mkdir()

    good = (ROOT / "slicejax" / "data" / "materials" / f"{MATERIAL}.toml").read_text()
    (d / f"{MATERIAL}.toml").write_text(good)
    (d / "broken.toml").write_text(good.replace("[params]", "[params\n"))
    (d / "nonutf8.toml").write_bytes(good.encode().replace(b"description = \"", b"description = \"\xff\xfe"))
    (d / "misnamed.toml").write_text(good)
    (d / "unknown_key.toml").write_text(good.replace(MATERIAL, "unknown_key") + "\nbogus = 1\n")
    lib = d / "lib_broken"
    lib.mkdir()
    (lib / "broken.toml").write_text(good.replace("[params]", "[params\n"))
    lib = d / "lib_nonutf8"
    lib.mkdir()
    (lib / "nonutf8.toml").write_bytes((d / "nonutf8.toml").read_bytes())

    tables = {
        "table_broken.toml": b"rows = [ { n_max = 667, e_s = 28\n",
        "table_nonutf8.toml": b"rows = [ { n_max = \"\xff\", e_s = 28, a_s = 180 } ]\n",
        "table_rows_str.toml": b"rows = \"all of them\"\n",
        "table_rows_int.toml": b"rows = [1, 2]\n",
        "table_no_rows.toml": b"source = \"nothing\"\n",
        "table_neg.toml": b"rows = [ { n_max = \"inf\", e_s = -20, a_s = 90 } ]\n",
        "table_nonutf8.csv": b"n_max,e_s,a_s\n\xff,20,90\n",
        "table_missing.csv": b"n_max,e_s\ninf,20\n",
        "table_words.csv": b"n_max,e_s,a_s\ninf,twenty,90\n",
        "table_empty.csv": b"n_max,e_s,a_s\n",
        "table_inf_step.csv": b"n_max,e_s,a_s\ninf,inf,90\n",
        "table_order.csv": b"n_max,e_s,a_s\n1000,20,90\n500,20,90\n",
        "study_broken.toml": b"[study\nname = 1\n",
        "study_nonutf8.toml": b"name = \"\xff\xfe\"\n",
        "profile_broken.toml": b"name = \"x\"\n[speed\n",
        "profile_nonutf8.toml": b"name = \"\xff\"\n",
    }
    for k, v in tables.items():
        (d / k).write_bytes(v)
    (d / "a_file").write_text("not a folder\n")
    (d / "out_dir.h5").mkdir()
    (d / "out_dir.png").mkdir()
    (d / "results").mkdir()  # an empty study folder (no results.h5)
    return d


def _snapshot(d: Path) -> dict:
    out = {}
    for p in sorted(d.rglob("*")):
        st = p.stat()
        if p.is_dir():
            out[str(p.relative_to(d))] = ("dir", st.st_mtime_ns)
        else:
            out[str(p.relative_to(d))] = (st.st_size, st.st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


# --------------------------------------------------------------------------- the table

S = "slicejax"
Y = "study"


def C(argv, env=None, prog=S, marks=()):
    """One case: argv with {D} for the fixture folder; env: variables set (values with {D})."""
    name = " ".join(a.replace("{D}/", "") for a in argv) + "".join(f" [{k}={v}]" for k, v in (env or {}).items())
    return pytest.param(prog, argv, env or {}, id=f"{prog} {name}"[:160], marks=marks)


SIM = ["simulate", "--material", MATERIAL, "--n", "400", *SMALL, "--no-mre"]
SIMG = ["simulate", "--material", MATERIAL, "--n", "400", *SMALL]
REC = ["reconstruct", "{D}/run.h5", "--out", "{D}/new.h5", *GRID]
BASE = ["baseline", "--method", "rbf", "--scheme", "1", "--material", MATERIAL, *GRID]
FIT = ["fit", "{D}/run.h5", "--model", "kurt"]
REN = ["render", "--material", MATERIAL, "--size", "16", "--out", "{D}/new.png"]
EVAL = ["eval", "{D}/good.csv", "--material", MATERIAL]
INF32 = "4294967396"  # 2^32 + 100: wrapped to 100 in int32

CASES = [
    # --- top level and argparse (one line, not a usage block)
    C(["bogus-command"]),
    C(["--bogus"]),
    C(["materials", "--bogus"]),
    C(["slices", "--e-s", "x", "--a-s", "90"]),
    C(["simulate", "--material", MATERIAL]),
    C(["simulate", "--material", MATERIAL, "--n", "abc"]),
    C(["simulate", "--material", MATERIAL, "--n", "1e3"]),
    C(["simulate", "--material", MATERIAL, "--bsdf", "{D}/nan_rgb.bsdf", "--n", "400"]),
    C([*SIM, "--interp", "bogus"]),
    C([*SIM, "--k", "lots"]),
    C(["reconstruct", "{D}/run.h5"]),
    C([*REC, "--interp", "bogus"]),
    C(["eval"]),
    C(["baseline", "--method", "rbf", "--scheme", "1", "--n", "400", "--material", MATERIAL]),
    C(["baseline", "--method", "rbf", "--material", MATERIAL]),
    C(["fit", "{D}/run.h5"]),
    C(["render", "--material", MATERIAL]),
    C([*REN, "--lights", "spot"]),
    C(["plan", "--n", "abc"]),
    C(["acquire", "{D}/run.h5"]),
    C(["device-emulator", "--port", "abc", "--material", MATERIAL]),
    C(["device-emulator", "--material", MATERIAL]),
    # --- materials: a broken library fails loudly
    C(["materials"], {"SLICEJAX_MATERIALS": "{D}/no_such_dir"}),
    C(["materials"], {"SLICEJAX_MATERIALS": "{D}/lib_broken"}),
    C(["materials"], {"SLICEJAX_MATERIALS": "{D}/lib_nonutf8"}),
    C(["materials", "--json"], {"SLICEJAX_MATERIALS": "{D}/lib_broken"}),
    # --- slices: placement bounds
    C(["slices", "--e-s", "0", "--a-s", "90"]),
    C(["slices", "--e-s", "-5", "--a-s", "90"]),
    C(["slices", "--e-s", "nan", "--a-s", "90"]),
    C(["slices", "--e-s", "inf", "--a-s", "90"]),
    C(["slices", "--e-s", "20", "--a-s", "7"]),
    C(["slices", "--e-s", "20", "--a-s", "0"]),
    C(["slices", "--e-s", "20", "--a-s", "400"]),
    C(["slices", "--e-s", "20", "--a-s", "nan"]),
    C(["slices", *SMALL, "--theta-max", "90"]),
    C(["slices", *SMALL, "--theta-max", "0"]),
    C(["slices", *SMALL, "--theta-max", "nan"]),
    C(["slices", *SMALL, "--min-step", "0"]),
    C(["slices", *SMALL, "--min-step", "-1"]),
    C(["slices", *SMALL, "--min-step", "nan"]),
    C(["slices", *SMALL, "--min-step", "inf"]),
    C(["slices", *SMALL, "--min-step", "1e-300"]),
    C(["slices", "--e-s", "0.01", "--a-s", "90"]),
    C(["slices", "--e-s", "20", "--a-s", "0.001"]),
    C(["slices", "--e-s", "20"]),
    C(["slices"]),
    # --- eval: direction files
    C(["eval", "{D}/missing.csv", "--material", MATERIAL]),
    C(["eval", "{D}/dirs_dir.csv", "--material", MATERIAL]),
    C(["eval", "{D}/utf8.csv", "--material", MATERIAL]),
    C(["eval", "{D}/oneline.csv", "--material", MATERIAL]),
    C(["eval", "{D}/empty.csv", "--material", MATERIAL]),
    C(["eval", "{D}/header_only.csv", "--material", MATERIAL]),
    C(["eval", "{D}/comments.csv", "--material", MATERIAL]),
    C(["eval", "{D}/three.csv", "--material", MATERIAL]),
    C(["eval", "{D}/five.csv", "--material", MATERIAL]),
    C(["eval", "{D}/words.csv", "--material", MATERIAL]),
    C(["eval", "{D}/partial_header.csv", "--material", MATERIAL]),
    C(["eval", "{D}/nan.csv", "--material", MATERIAL]),
    C(["eval", "{D}/inf.csv", "--material", MATERIAL]),
    C(["eval", "{D}/theta95.csv", "--material", MATERIAL]),
    C(["eval", "{D}/theta_neg.csv", "--material", MATERIAL]),
    C(["eval", "{D}/good.csv"]),
    C([*EVAL, "--brdf", "{D}/brdf.h5"]),
    C(["eval", "{D}/good.csv", "--material", "no-such-material"]),
    C(["eval", "{D}/good.csv", "--material", "{D}/broken.toml"]),
    C(["eval", "{D}/good.csv", "--material", "{D}/nonutf8.toml"]),
    C(["eval", "{D}/good.csv", "--material", "{D}/misnamed.toml"]),
    C(["eval", "{D}/good.csv", "--material", "{D}/unknown_key.toml"]),
    C(["eval", "{D}/good.csv", "--bsdf", "{D}/missing_rgb.bsdf"]),
    C(["eval", "{D}/good.csv", "--bsdf", "{D}/nan_rgb.bsdf"]),
    C(["eval", "{D}/good.csv", "--bsdf", "{D}/inf_rgb.bsdf"]),
    C(["eval", "{D}/good.csv", "--bsdf", "{D}/neg_rgb.bsdf"]),
    C(["eval", "{D}/good.csv", "--bsdf", "{D}/vndf_nan_rgb.bsdf"]),
    C(["eval", "{D}/good.csv", "--bsdf", "{D}/truncated_rgb.bsdf"]),
    C(["eval", "{D}/good.csv", "--bsdf", "{D}/magic_rgb.bsdf"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/missing.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/run_dir.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/run.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_nan.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_neg.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_no_grid.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_grid_json.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_grid_str.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_grid_key.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_grid_zero.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_grid_other.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_shape.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_no_ds.h5"]),
    C(["eval", "{D}/good.csv", "--brdf", "{D}/brdf_truncated.h5"]),
    # --- simulate: budget, Algorithm 1, grid, outputs, sources, tables
    C(["simulate", "--material", MATERIAL, "--n", "0", *SMALL, "--no-mre"]),
    C(["simulate", "--material", MATERIAL, "--n", "-5", *SMALL, "--no-mre"]),
    C(["simulate", "--material", MATERIAL, "--n", INF32, *SMALL, "--no-mre"]),
    C(["simulate", "--material", MATERIAL, "--n", "105698", *SMALL, "--no-mre"]),
    C(["simulate", "--material", MATERIAL, "--n", INF32, "--no-mre"]),
    C(["simulate", "--material", MATERIAL, "--n", "200", *SMALL, "--no-mre"]),
    C([*SIM, "--k", "0"]),
    C([*SIM, "--k", "1.5"]),
    C([*SIM, "--k", "-0.1"]),
    C([*SIM, "--k", "nan"]),
    C([*SIM, "--p1", "-1"]),
    C([*SIM, "--p2", "1000000"]),
    C([*SIM, "--p1", "1000000"]),
    C([*SIM, "--p1", "0", "--p2", "0"]),
    C([*SIM, "--p1", "60", "--p2", "60"]),
    C([*SIMG, "--theta-step", "0", "--phi-step", "30"]),
    C([*SIMG, "--theta-step", "10", "--phi-step", "0"]),
    C([*SIMG, "--theta-step", "nan", "--phi-step", "30"]),
    C([*SIMG, "--theta-step", "inf", "--phi-step", "30"]),
    C([*SIMG, "--theta-step", "-10", "--phi-step", "30"]),
    C([*SIMG, "--theta-step", "7", "--phi-step", "30"]),
    C([*SIMG, "--theta-step", "10", "--phi-step", "7"]),
    C([*SIMG, "--theta-step", "0.01", "--phi-step", "30"]),
    C([*SIMG, "--theta-step", "1e-300", "--phi-step", "1e-300"]),
    C([*SIM, "--theta-max", "95"]),
    C([*SIM, "--min-step", "0"]),
    C(["simulate", "--material", MATERIAL, "--n", "400", "--e-s", "0.01", "--a-s", "90", "--no-mre"]),
    C(["simulate", "--material", MATERIAL, "--n", "400", "--e-s", "20", "--no-mre"]),
    C([*SIM, "--out", "{D}/out_dir.h5"]),
    C([*SIM, "--out", "{D}/no_such_dir/run.h5"]),
    C([*SIM, "--out", "{D}/a_file/run.h5"]),
    C(["simulate", "--material", "{D}/" + MATERIAL + ".toml", "--n", "400", *SMALL, "--no-mre",
       "--out", "{D}/" + MATERIAL + ".toml"]),
    C(["simulate", "--material", MATERIAL, "--n", "400", "--no-mre", "--table", "{D}/table_order.csv",
       "--out", "{D}/table_order.csv"]),
    C(["simulate", "--material", MATERIAL, "--n", "400", "--no-mre", "--out", ""]),
    C(["simulate", "--material", "no-such-material", "--n", "400", *SMALL, "--no-mre"]),
    C(["simulate", "--material", "{D}/broken.toml", "--n", "400", *SMALL, "--no-mre"]),
    C(["simulate", "--material", "{D}/nonutf8.toml", "--n", "400", *SMALL, "--no-mre"]),
    C(["simulate", "--bsdf", "{D}/nan_rgb.bsdf", "--n", "400", *SMALL, "--no-mre"]),
    C(["simulate", "--bsdf", "{D}/neg_rgb.bsdf", "--n", "400", *SMALL, "--no-mre"]),
    C(["simulate", "--bsdf", "{D}/missing_rgb.bsdf", "--n", "400", *SMALL, "--no-mre"]),
    C(["simulate", "--bsdf", "{D}/dirs_dir.csv", "--n", "400", *SMALL, "--no-mre"]),
    *[C(["simulate", "--material", MATERIAL, "--n", "400", "--no-mre", "--table", "{D}/" + t])
      for t in ("table_broken.toml", "table_nonutf8.toml", "table_rows_str.toml", "table_rows_int.toml",
                "table_no_rows.toml", "table_neg.toml", "table_nonutf8.csv", "table_missing.csv",
                "table_words.csv", "table_empty.csv", "table_inf_step.csv", "table_order.csv",
                "missing.csv", "dirs_dir.csv")],
    # --- reconstruct: outputs, then every kind of broken RUN.h5
    C(["reconstruct", "{D}/run.h5", "--out", "{D}/run.h5", *GRID]),
    C(["reconstruct", "{D}/run.h5", "--out", "{D}/./run.h5", *GRID]),
    C(["reconstruct", "{D}/run.h5", "--out", "{D}/run_link.h5", *GRID]),
    C(["reconstruct", "{D}/run.h5", "--out", "{D}/run_hardlink.h5", *GRID]),
    C(["reconstruct", "{D}/run.h5", "--out", "{D}/out_dir.h5", *GRID]),
    C(["reconstruct", "{D}/run.h5", "--out", "{D}/no_such_dir/brdf.h5", *GRID]),
    C(["reconstruct", "{D}/run.h5", "--out", "{D}/a_file/brdf.h5", *GRID]),
    C(["reconstruct", "{D}/run.h5", "--out", "{D}", *GRID]),
    C([*REC[:4], "--theta-step", "0", "--phi-step", "30"]),
    C([*REC[:4], "--theta-step", "10", "--phi-step", "nan"]),
    C([*REC[:4], "--theta-step", "7", "--phi-step", "30"]),
    C([*REC[:4], "--theta-step", "0.01", "--phi-step", "0.01"]),
    *[C(["reconstruct", "{D}/" + r, "--out", "{D}/new.h5", *GRID])
      for r in ("missing.h5", "run_dir.h5", "run_truncated.h5", "run_empty.h5", "run_nan.h5", "run_neg.h5",
                "run_inf_dirs.h5", "run_no_placement.h5", "run_placement_json.h5", "run_placement_int.h5",
                "run_placement_list.h5", "run_e_s0.h5", "run_placement_key.h5", "run_format.h5",
                "run_version_str.h5", "run_version_2.h5", "run_interp.h5", "run_no_values.h5",
                "run_short_values.h5", "run_text_values.h5", "brdf.h5", "good.csv")],
    # --- baseline
    C(["baseline", "--method", "bogus", "--scheme", "1", "--material", MATERIAL]),
    C([*BASE, "--kernel", "bogus"]),
    C([*BASE, "--transform", "bogus"]),
    C([*BASE, "--shape", "0"]),
    C([*BASE, "--shape", "nan"]),
    C([*BASE, "--shape", "inf"]),
    C(["baseline", "--method", "barycentric", "--scheme", "0", "--material", MATERIAL]),
    C(["baseline", "--method", "barycentric", "--scheme", "31", "--material", MATERIAL]),
    C(["baseline", "--method", "barycentric", "--n", "0", "--material", MATERIAL]),
    C(["baseline", "--method", "barycentric", "--n", INF32, "--material", MATERIAL]),
    C(["baseline", "--method", "barycentric", "--scheme", "1", "--material", MATERIAL, "--theta-step", "0"]),
    C(["baseline", "--method", "barycentric", "--scheme", "1", "--material", MATERIAL, "--phi-step", "7"]),
    C(["baseline", "--method", "barycentric", "--scheme", "1", "--material", MATERIAL, "--theta-step", "0.01"]),
    C(["baseline", "--method", "barycentric", "--scheme", "1", "--material", "no-such-material", *GRID]),
    C(["baseline", "--method", "barycentric", "--scheme", "1", "--bsdf", "{D}/nan_rgb.bsdf", *GRID]),
    C(["baseline", "--method", "barycentric", "--scheme", "1", "--material", "{D}/broken.toml", *GRID]),
    # --- fit
    C([*FIT[:2], "--model", "bogus"]),
    C([*FIT, "--lobes", "0"]),
    C([*FIT, "--lobes", "1000000000"]),
    C([*FIT, "--points", "0"]),
    C([*FIT, "--points", INF32]),
    C([*FIT, "--holdout", "-1"]),
    C([*FIT, "--starts", "0"]),
    C([*FIT, "--starts", "1000000000"]),
    C([*FIT, "--max-steps", "0"]),
    C([*FIT, "--seed", "-1"]),
    C([*FIT, "--gamma", "nan"]),
    C([*FIT, "--mcmc", "--steps", "0"]),
    C([*FIT, "--mcmc", "--steps", INF32]),
    C([*FIT, "--mcmc", "--burn", "5000"]),
    C([*FIT, "--mcmc", "--walkers", "0"]),
    C([*FIT, "--corner", "{D}/c.png"]),
    C([*FIT, "--out", "{D}/run.h5"]),
    C([*FIT, "--out", "{D}/out_dir.h5"]),
    C([*FIT, "--out", "{D}/no_such_dir/fit.h5"]),
    C([*FIT, "--out", "{D}/fit.txt"]),
    C([*FIT, "--mcmc", "--corner", "{D}/run.h5"]),
    C([*FIT, "--mcmc", "--out", "{D}/fit.h5", "--corner", "{D}/fit.h5"]),
    C(["fit", "--model", "kurt"]),
    C(["fit", "{D}/run.h5", "--material", MATERIAL, "--model", "kurt"]),
    *[C(["fit", "{D}/" + r, "--model", "kurt"])
      for r in ("missing.h5", "run_dir.h5", "run_truncated.h5", "run_nan.h5", "run_neg.h5", "run_no_placement.h5",
                "run_e_s0.h5", "run_format.h5", "brdf_nan.h5", "brdf_neg.h5", "brdf_no_grid.h5",
                "brdf_grid_json.h5", "brdf_grid_zero.h5", "brdf_shape.h5")],
    C(["fit", "--bsdf", "{D}/nan_rgb.bsdf", "--model", "kurt"]),
    C(["fit", "--material", "{D}/broken.toml", "--model", "kurt"]),
    # --- render
    C([*REN[:-1], "{D}/new.jpg"]),
    C([*REN[:-1], "{D}/out_dir.png"]),
    C([*REN[:-1], "{D}/no_such_dir/new.png"]),
    C([*REN[:-1], "{D}/a_file/new.png"]),
    C(["render", "--material", MATERIAL, "--out", "{D}/new.png", "--size", "0"]),
    C(["render", "--material", MATERIAL, "--out", "{D}/new.png", "--size", INF32]),
    C([*REN, "--patch-theta", "90"]),
    C([*REN, "--patch-theta", "nan"]),
    C([*REN, "--scale", "0"]),
    C([*REN, "--scale", "nan"]),
    C([*REN, "--scale", "inf"]),
    C([*REN, "--background", "2"]),
    C([*REN, "--background", "nan"]),
    C(["render", "--out", "{D}/new.png"]),
    C(["render", "{D}/brdf_nan.h5", "--out", "{D}/new.png", "--size", "16"]),
    C(["render", "{D}/brdf_no_grid.h5", "--out", "{D}/new.png", "--size", "16"]),
    C(["render", "{D}/missing.h5", "--out", "{D}/new.png", "--size", "16"]),
    C(["render", "{D}/good.csv", "--out", "{D}/new.png", "--size", "16"]),
    C(["render", "--material", "no-such-material", "--out", "{D}/new.png", "--size", "16"]),
    C(["render", "--bsdf", "{D}/nan_rgb.bsdf", "--out", "{D}/new.png", "--size", "16"]),
    C([*REN, "--reference", "{D}/missing.h5"]),
    C([*REN, "--reference", "{D}/brdf_neg.h5"]),
    C([*REN, "--reference", "{D}/good.csv"]),
    # --- plan / acquire / device-emulator: cases handled by argparse or the readers here
    C(["plan", "--n", "400", "--no-estimate", "--out", "{D}/p.json", "--table", "{D}/table_broken.toml"]),
    C(["plan", "--n", "400", "--no-estimate", "--out", "{D}/p.json", "--table", "{D}/table_nonutf8.csv"]),
    C(["plan", "--n", "400", *SMALL, "--e-s", "0", "--no-estimate", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", "--e-s", "0.01", "--a-s", "90", "--no-estimate", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", *SMALL, "--estimate-material", "{D}/broken.toml", "--out", "{D}/p.json"]),
    C(["device-emulator", "--port", "0", "--material", "{D}/broken.toml", "--idle-timeout", "1",
       "--max-seconds", "2"]),
    C(["device-emulator", "--port", "0", "--material", "{D}/nan_rgb.bsdf", "--idle-timeout", "1",
       "--max-seconds", "2"]),
    # --- python -m slicejax.study
    C(["bogus"], prog=Y),
    C(["placement", "--bogus"], prog=Y),
    C(["placement", "--config", "{D}/missing.toml"], prog=Y),
    C(["placement", "--config", "{D}/run_dir.h5"], prog=Y),
    C(["placement", "--config", "{D}/study_broken.toml"], prog=Y),
    C(["placement", "--config", "{D}/study_nonutf8.toml"], prog=Y),
    C(["placement", "--config", "{D}/run.h5"], prog=Y),
    C(["placement", "--quick", "--config", "{D}/" + MATERIAL + ".toml"], prog=Y),
    C(["placement", "--quick", "--out", "{D}/a_file"], prog=Y),
    C(["placement", "--quick", "--out", "{D}/a_file/sub"], prog=Y),
    C(["placement", "--quick", "--extrapolate", "{D}/study_broken.toml"], prog=Y),
    C(["placement", "--config", "{D}/" + MATERIAL + ".toml"], prog=Y),
    C(["stability"], prog=Y),
    C(["stability", "--from", "{D}/no_such_dir"], prog=Y),
    C(["stability", "--from", "{D}/a_file"], prog=Y),
    C(["stability", "--from", "{D}/results"], prog=Y),
    C(["stability", "--from", "{D}/results", "--out", "{D}/a_file"], prog=Y),
    C(["compare", "--config", "{D}/missing.toml"], prog=Y),
    C(["compare", "--config", "{D}/study_broken.toml"], prog=Y),
    C(["compare", "--config", "{D}/study_nonutf8.toml"], prog=Y),
    C(["compare", "--config", "{D}/" + MATERIAL + ".toml"], prog=Y),
    C(["compare", "--out", "{D}/a_file"], prog=Y),
    C(["compare", "--bogus"], prog=Y),
    C(["bench", "--n", "0"], prog=Y),
    C(["bench", "--n", "abc"], prog=Y),
    C(["bench", "--n", INF32], prog=Y),
    C(["bench", "--repeat", "0"], prog=Y),
    C(["bench", "--repeat", "1000000"], prog=Y),
    C(["bench", "--material", "no-such-material"], prog=Y),
    C(["acquisition", "--n", "0"], prog=Y),
    C(["acquisition", "--n", INF32], prog=Y),
    C(["acquisition", "--n", "abc"], prog=Y),
    C(["acquisition", "--methods", "bogus"], prog=Y),
    C(["acquisition", "--interp", "bogus"], prog=Y),
    C(["acquisition", "--out", "{D}/a_file"], prog=Y),
    C(["acquisition", "--table", "{D}/table_broken.toml"], prog=Y),
    C(["acquisition", "--table", "{D}/missing.csv"], prog=Y),
    C(["acquisition", "--materials", "no-such-material"], prog=Y),
]

# failing today because of code in the runner (runner/cli.py, plan, journal, acquire,
# emulator); non-strict xfail keeps the suite green until those fixes are merged
PENDING = (pytest.mark.runner_pending, pytest.mark.xfail(reason="fix pending in the runner", strict=False))


def R(argv, env=None):
    """A runner case that fails today because of runner code."""
    return C(argv, env)


RUNNER_CASES = [
    C(["plan", "--n", "0", *SMALL, "--no-estimate", "--out", "{D}/p.json"]),
    C(["plan", "--n", "-1", *SMALL, "--no-estimate", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", *SMALL, "--no-estimate"]),
    C(["plan", "--n", "400", *SMALL, "--no-estimate", "--out", "{D}/p.txt"]),
    R(["plan", "--n", INF32, *SMALL, "--no-estimate", "--out", "{D}/p.json"]),
    R(["plan", "--n", "105698", *SMALL, "--no-estimate", "--out", "{D}/p.json"]),
    R(["plan", "--n", "400", *SMALL, "--k", "2", "--no-estimate", "--out", "{D}/p.json"]),
    R(["plan", "--n", "400", *SMALL, "--k", "nan", "--no-estimate", "--out", "{D}/p.json"]),
    R(["plan", "--n", "400", *SMALL, "--p2", "1000000", "--no-estimate", "--out", "{D}/p.json"]),
    R(["plan", "--n", "400", *SMALL, "--p1", "-1", "--no-estimate", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", *SMALL, "--min-step", "0", "--no-estimate", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", *SMALL, "--theta-max", "95", "--no-estimate", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", *SMALL, "--device-profile", "{D}/profile_broken.toml", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", *SMALL, "--device-profile", "{D}/profile_nonutf8.toml", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", *SMALL, "--device-profile", "{D}/missing.toml", "--out", "{D}/p.json"]),
    C(["plan", "--n", "400", *SMALL, "--estimate-material", "no-such-material", "--out", "{D}/p.json"]),
    R(["plan", "--n", "400", *SMALL, "--no-estimate", "--out", "{D}/out_dir.h5"]),
    R(["plan", "--n", "400", *SMALL, "--no-estimate", "--out", "{D}/no_such_dir/p.json"]),
    C(["plan", "--n", "400", "--no-estimate", "--table", "{D}/table_order.csv", "--out", "{D}/table_order.csv"]),
    C(["plan", "--show", "{D}/missing.json"]),
    C(["plan", "--show", "{D}/run.h5"]),
    C(["plan", "--show", "{D}/utf8.csv"]),
    C(["plan", "--show", "{D}/plan.json", "--n", "400"]),
    C(["acquire", "{D}/missing.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/j.h5"]),
    C(["acquire", "{D}/run.h5", "--device", "sim:" + MATERIAL, "--journal", "{D}/j.h5"]),
    C(["acquire", "{D}/plan.json", "--device", "bogus:x", "--journal", "{D}/j.h5"]),
    C(["acquire", "{D}/plan.json", "--device", "sim:no-such-material", "--journal", "{D}/j.h5"]),
    C(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL + "?noise=-1", "--journal", "{D}/j.h5"]),
    C(["acquire", "{D}/plan.json", "--device", "tcp://127.0.0.1:99999", "--journal", "{D}/j.h5"]),
    C(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/j.h5", "--retries", "-1"]),
    C(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/j.h5",
       "--request-size", "0"]),
    R(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/j.h5", "--backoff", "nan"]),
    R(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/j.h5",
       "--progress-interval", "-1"]),
    R(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/out_dir.h5"]),
    R(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/no_such_dir/j.h5"]),
    R(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/plan.json"]),
    R(["acquire", "{D}/plan.json", "--device", "sim:" + MATERIAL, "--journal", "{D}/journal_nan.h5", "--resume"]),
    *[C(["device-emulator", "--port", "0", "--material", MATERIAL, *extra, "--idle-timeout", "1",
         "--max-seconds", "2"])
      for extra in (["--noise", "-1"], ["--seed", "-1"], ["--faults", "bogus:0.5"], ["--faults", "timeout:2"],
                    ["--faults", "nan:x"], ["--profile", "{D}/profile_broken.toml"],
                    ["--profile", "{D}/profile_nonutf8.toml"])],
    *[C(["device-emulator", "--port", "0", "--material", MATERIAL, *extra, "--idle-timeout", "1",
         "--max-seconds", "2"])
      for extra in (["--noise", "nan"], ["--latency", "nan"], ["--dead-after", "-1"])],
    C(["device-emulator", "--port", "70000", "--material", MATERIAL, "--idle-timeout", "1"]),
    C(["device-emulator", "--port", "-1", "--material", MATERIAL, "--idle-timeout", "1"]),
    C(["device-emulator", "--port", "0", "--material", "no-such-material", "--idle-timeout", "1"]),
    C(["device-emulator", "--port", "0", "--material", MATERIAL, "--idle-timeout", "-1", "--max-seconds", "2"]),
    C(["device-emulator", "--port", "0", "--material", MATERIAL, "--idle-timeout", "1", "--max-seconds", "0"]),
]


@pytest.fixture(scope="module")
def links(D):
    """A symbolic and a hard link to run.h5 (outputs naming an input by another path)."""
    (D / "run_link.h5").symlink_to(D / "run.h5")
    (D / "run_hardlink.h5").hardlink_to(D / "run.h5")
    return D


@pytest.fixture(scope="module")
def plan_file(D):
    """A valid plan, for the acquire cases (written once, before any snapshot)."""
    p = D / "plan.json"
    cli.main(["plan", "--n", "400", *SMALL, "--no-estimate", "--out", str(p)])
    return p


def _run(prog, argv, env, D, capsys, monkeypatch):
    for k, v in env.items():
        monkeypatch.setenv(k, v.replace("{D}", str(D)))
    monkeypatch.chdir(D)
    argv = [a.replace("{D}", str(D)) for a in argv]
    capsys.readouterr()
    before = _snapshot(D)
    try:
        rc = (cli.main if prog == S else study_cli.main)(argv)
    except SystemExit as e:  # argparse
        rc = e.code
    out, err = capsys.readouterr()
    after = _snapshot(D)
    lines = err.splitlines()
    assert rc == 2, f"exit status {rc}; stderr: {err[-600:]}"
    assert "Traceback" not in err
    assert len(lines) == 1, f"{len(lines)} lines on stderr: {err[-600:]}"
    assert len(lines[0]) <= 300, lines[0]
    assert "error" in lines[0]
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
    assert not changed, f"files written or changed: {changed}"


@pytest.mark.parametrize("prog,argv,env", CASES)
def test_bad_input(prog, argv, env, links, plan_file, capsys, monkeypatch):
    _run(prog, argv, env, links, capsys, monkeypatch)


@pytest.mark.parametrize("prog,argv,env", RUNNER_CASES)
def test_bad_input_runner(prog, argv, env, links, plan_file, capsys, monkeypatch):
    _run(prog, argv, env, links, capsys, monkeypatch)


def test_table_size():
    assert len(CASES) + len(RUNNER_CASES) >= 150
