"""Properties of the 4D reconstruction (paper Sec. 5, decision 4)."""

import jax.numpy as jnp
import numpy as np
import pytest
from test_sampling import run

from slicejax import pipeline
from slicejax import reconstruct as R
from slicejax.grid import Grid
from slicejax.io.materials import library
from slicejax.io.reference import tabulate
from slicejax.io.tables import PAPER_TABLE, placement_for
from slicejax.reconstruct import pointwise as P
from slicejax.slices import Placement

SMALL = Grid(theta_step=10, phi_step=20)


@pytest.mark.parametrize("hv", [True, False])
@pytest.mark.parametrize("interp", ["linear", "pchip"])
def test_constant_material_reconstructs_exactly(hv, interp):
    const = lambda d: np.tile([0.2, 0.3, 0.4], (len(d), 1))  # noqa: E731
    st, g, s, _ = run(Placement(20, 60, hv=hv), 1000, table=const)
    rec = pipeline.reconstruct_grid(st.placement, s.measured, s.values, SMALL, interp)
    ref = np.broadcast_to(np.array([0.2, 0.3, 0.4], np.float32), rec.shape)
    mre = 100 * np.mean(np.abs(rec - ref) / ref)
    assert mre < 1e-6  # percent (the bound); the output is float32 like the reference


@pytest.mark.parametrize("hv", [True, False])
@pytest.mark.parametrize("interp", ["linear", "pchip"])
def test_reconstruction_returns_measured_values(hv, interp):
    st, g, s, _ = run(Placement(20, 60, hv=hv), 2000)
    m = np.asarray(s.measured)
    d = st.dirs[m]
    got = P.reconstruct_at_jit(P.point_geometry(st, d), s.measured, s.values, interp)
    np.testing.assert_allclose(got, np.asarray(s.values)[m], rtol=1e-12, atol=1e-14)
    # the same directions given as their reciprocal images
    got = P.reconstruct_at_jit(P.point_geometry(st, d[:, [2, 3, 0, 1]]), s.measured, s.values, interp)
    np.testing.assert_allclose(got, np.asarray(s.values)[m], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("hv", [True, False])
def test_reconstruction_of_reciprocal_material_is_reciprocal(hv):
    st, g, s, _ = run(Placement(16, 36, hv=hv), 5000)
    rg = R.recon_geometry(st, SMALL)
    rec = np.asarray(R.reconstruct_grid_jit(rg, s.measured, s.values, "pchip"))
    recip = np.transpose(rec, (1, 0, 3, 2, 4))  # f(ti, tv, pi, pv) -> f(tv, ti, pv, pi)
    np.testing.assert_allclose(rec, recip, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("hv", [True, False])
def test_pointwise_reconstruction_is_reciprocal_off_grid(hv):
    st, g, s, _ = run(Placement(16, 36, hv=hv), 5000)
    rng = np.random.default_rng(3)
    d = np.stack([rng.uniform(0, 80, 4000), rng.uniform(0, 360, 4000),
                  rng.uniform(0, 80, 4000), rng.uniform(0, 360, 4000)], 1)
    a = P.reconstruct_at_jit(P.point_geometry(st, d), s.measured, s.values, "pchip")
    b = P.reconstruct_at_jit(P.point_geometry(st, d[:, [2, 3, 0, 1]]), s.measured, s.values, "pchip")
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def test_mre_falls_as_n_grows_on_a_smooth_kurt_material():
    brdf = library()["kurt-fabric-beige-linen"].build()
    grid = Grid(theta_step=4, phi_step=6)
    ref = jnp.asarray(tabulate(brdf, grid))
    mres = []
    for n in (2000, 8911, 18721):
        e_s, a_s, _ = placement_for(n, PAPER_TABLE)
        placement = Placement(e_s, a_s)
        s = pipeline.simulate(brdf, n, placement)
        mres.append(pipeline.grid_mre(placement, s.measured, s.values, ref, grid)[0])
    assert mres[0] > mres[1] > mres[2], mres


def test_reconstruct_package_imports_form_no_cycle():
    """The pointwise formula (the kernels' specification) shares only the lattice with them,
    and no module of the package imports one that imports it back."""
    import ast
    from pathlib import Path

    root = Path(R.__file__).parent
    mods = {p.stem for p in root.glob("*.py")} - {"__init__"}
    deps = {}
    for m in mods:
        got = set()
        for node in ast.walk(ast.parse((root / f"{m}.py").read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "slicejax.reconstruct":
                got |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("slicejax.reconstruct."):
                got.add(node.module.split(".")[2])
            elif isinstance(node, ast.Import):
                got |= {a.name.split(".")[2] for a in node.names if a.name.startswith("slicejax.reconstruct.")}
        assert got <= mods, (m, got - mods)  # nothing from the package's __init__
        deps[m] = got
    assert deps["pointwise"] == {"lattice"} and deps["lattice"] == set()
    seen, done = set(), set()

    def visit(m):
        assert m not in seen - done, f"import cycle through {m}"
        if m not in done:
            seen.add(m)
            for d in deps[m]:
                visit(d)
            done.add(m)

    for m in mods:
        visit(m)
