"""The material library (slicejax/data/materials/*.toml) and its loader.

Every file must load, build and behave physically (reciprocity, non-negative, albedo ≤ 1
at normal incidence); bad files must fail with ONE line naming file, key and range.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax.brdf import BRDF
from slicejax.io.materials import (
    ENV_VAR,
    MaterialError,
    MaterialSpec,
    default_dir,
    library,
    load_material_file,
)
from slicejax.models import make_model

_eval = eqx.filter_jit(lambda m, d: jax.vmap(m)(d))

# Ward 1992, Table 1, as reproduced in SideFX Houdini's docs (ρd, ρs, αx, αy): checks the files.
WARD_TABLE = {
    "rolled-brass": (0.10, 0.33, 0.05, 0.16),
    "rolled-aluminium": (0.10, 0.21, 0.04, 0.09),
    "lightly-brushed-aluminium": (0.15, 0.19, 0.088, 0.13),
    "varnished-plywood": (0.25, 0.025, 0.04, 0.11),
    "enamel-finished-metal": (0.25, 0.047, 0.08, 0.096),
    "painted-cardboard": (0.19, 0.043, 0.076, 0.085),
    "white-ceramic-tile": (0.70, 0.05, 0.071, 0.071),
    "grey-glossy-paper": (0.29, 0.083, 0.082, 0.082),
    "ivory-plastic": (0.45, 0.043, 0.13, 0.13),
    "plastic-laminate": (0.67, 0.07, 0.092, 0.092),
}
KURT_NAMES = [
    "kurt-brushed-aluminium",
    "kurt-purple-satin",
    "kurt-yellow-satin",
    "kurt-red-velvet",
    "kurt-wood",
    "kurt-fabric-blue-cotton",
    "kurt-fabric-green-silk",
    "kurt-fabric-grey-polyester",
    "kurt-fabric-beige-linen",
    "kurt-fabric-orange-nylon",
]
ROTATED = {"kurt-brushed-aluminium-rot30": 30.0, "kurt-purple-satin-rot67.5": 67.5}


@pytest.fixture(scope="module")
def lib() -> dict[str, MaterialSpec]:
    return library()


def random_dirs(n: int, seed: int) -> np.ndarray:
    """Direction pairs (n, 4) in RADIANS, θ in [0, 89°], φ in [-π, π)."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, np.radians(89.0), size=(n, 2))
    p = rng.uniform(-np.pi, np.pi, size=(n, 2))
    return np.stack([t[:, 0], p[:, 0], t[:, 1], p[:, 1]], axis=-1)


def test_required_materials_present(lib):
    required = {f"ward-{k}" for k in WARD_TABLE} | set(KURT_NAMES) | set(ROTATED)
    required.add("lambert-grey")
    assert required <= set(lib), sorted(required - set(lib))
    assert list(lib) == sorted(lib)


def test_every_file_loads_builds_and_is_physical(lib):
    dirs = jnp.asarray(random_dirs(400, seed=1))
    for name, spec in lib.items():
        assert spec.name == name == spec.path.stem
        assert spec.source and spec.description
        assert name.split("-")[0] == spec.model.split("-")[0]  # named by model family
        model = spec.build()
        assert isinstance(model, BRDF)
        f = np.asarray(_eval(model, dirs))
        assert f.shape == (400, 3) and np.all(np.isfinite(f)) and np.all(f >= 0), name
        # Reciprocity: the swap is an exact symmetry of every model's arithmetic up to
        # the order of commutative float ops (rounding level).
        g = np.asarray(_eval(model, dirs[:, jnp.array([2, 3, 0, 1])]))
        np.testing.assert_allclose(f, g, rtol=1e-13, atol=0, err_msg=name)


def test_float32_values_and_gradients_finite_at_grazing(lib):
    """The library's default precision, up to θ = 90° (α ≤ 0.5 throughout the library)."""
    dirs = jnp.asarray(
        np.radians(
            [
                [90.0, 0.0, 90.0, 180.0],
                [89.99999, 10.0, 89.99999, 190.0],
                [89.9999, 0.0, 89.99, 180.0],
                [89.9, 0.0, 89.9, 0.0],
                [0.0, 0.0, 0.0, 0.0],
                [60.0, 30.0, 89.99999, 210.0],
            ]
        ),
        dtype=jnp.float32,
    )

    @eqx.filter_jit
    def grads(m, d):
        return jax.vmap(jax.grad(lambda m, x: jnp.sum(m(x)), argnums=(0, 1)), (None, 0))(m, d)

    for name, spec in lib.items():
        m32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), spec.build())
        assert np.all(np.isfinite(np.asarray(_eval(m32, dirs)))), name
        for leaf in jax.tree_util.tree_leaves(grads(m32, dirs)):
            assert np.all(np.isfinite(np.asarray(leaf))), name


def test_provenance_is_stated(lib):
    for name, spec in lib.items():
        if name.startswith("ward-"):
            assert spec.source.startswith("Ward 1992, Table 1"), name
        else:
            assert spec.source.startswith("synthetic:"), name
        if name.startswith("kurt-"):
            assert "no fitted Kurt parameter table" in spec.source, name


def test_ward_files_match_the_published_table(lib):
    for key, (rd, rs, ax, ay) in WARD_TABLE.items():
        spec = lib[f"ward-{key}"]
        assert spec.model == "ward" and spec.gamma_deg == 0.0
        for p, v in zip(("rho_d", "rho_s", "ax", "ay"), (rd, rs, ax, ay), strict=True):
            assert spec.params[p] == (v, v, v), (key, p)  # grey: one value per channel


def test_kurt_library_spans_widths_and_anisotropy(lib):
    ms, ratios = [], []
    for name in KURT_NAMES:
        spec = lib[name]
        assert 1 <= len(spec.params["lobes"]) <= 2
        for lobe in spec.params["lobes"]:
            mx, my = np.array(lobe["mx"]), np.array(lobe["my"])
            ms += [*mx, *my]
            ratios += list(np.maximum(mx, my) / np.minimum(mx, my))
    assert min(ms) <= 0.05 and max(ms) >= 0.5
    assert min(ratios) <= 1.5 + 1e-9 and max(ratios) >= 10 - 1e-9
    # Coloured: at least one material has per-channel (non-grey) diffuse.
    assert any(len(set(lib[n].params["kd"])) == 3 for n in KURT_NAMES)


@pytest.mark.parametrize("rotated, gamma", list(ROTATED.items()))
def test_rotated_variants(lib, rotated, gamma):
    spec = lib[rotated]
    base = lib[rotated.rsplit("-rot", 1)[0]]
    assert spec.gamma_deg == gamma and spec.params == base.params
    dirs = random_dirs(200, seed=3)
    shifted = dirs.copy()
    shifted[:, [1, 3]] -= np.radians(gamma)
    # Same φ − γ up to one rounding of the argument.
    np.testing.assert_allclose(
        _eval(spec.build(), jnp.asarray(dirs)),
        _eval(base.build(), jnp.asarray(shifted)),
        rtol=1e-10,
        atol=1e-250,
    )


def test_albedo_at_most_one_at_normal_incidence(lib):
    """Physically plausible: directional albedo ∫ f cosθv dωv ≤ 1 at θi = 0, per channel."""
    n = 256
    x, w = np.polynomial.legendre.leggauss(n)
    th, wt = (x + 1) * np.pi / 4, w * np.pi / 4
    ph = np.arange(2 * n) * np.pi / n
    T, P = np.meshgrid(th, ph, indexing="ij")
    weights = jnp.asarray((wt[:, None] * np.sin(T) * np.cos(T) * (np.pi / n)).ravel())
    dirs = jnp.asarray(np.stack([np.zeros(T.size), np.zeros(T.size), T.ravel(), P.ravel()], -1))
    for name, spec in lib.items():
        albedo = np.asarray(weights @ _eval(spec.build(), dirs))
        # At θi = 0 the lobes peak at θv = 0 where the GL nodes cluster: halving or
        # doubling the 256 nodes changes every library albedo by < 2e-9, so the
        # quadrature error cannot decide this bound.
        assert np.all(albedo <= 1.0), (name, albedo)
        assert np.all(albedo > 0), (name, albedo)
        if spec.model == "lambert":
            np.testing.assert_allclose(albedo, spec.params["kd"], rtol=1e-12)


def test_build_matches_make_model_and_to_dict(lib):
    spec = lib["kurt-brushed-aluminium-rot30"]
    d = spec.to_dict()
    assert d["gamma_deg"] == 30.0 and d["name"] == spec.name
    rebuilt = make_model(d["model"], d["params"], d["gamma_deg"])
    dirs = jnp.asarray(random_dirs(16, seed=5))
    np.testing.assert_array_equal(_eval(rebuilt, dirs), _eval(spec.build(), dirs))


def test_default_dir_and_env_override(tmp_path, monkeypatch, lib):
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert default_dir().is_dir() and default_dir().name == "materials"
    assert (default_dir() / "lambert-grey.toml").is_file()
    (tmp_path / "only-one.toml").write_text(GOOD_KURT.replace("NAME", "only-one"))
    monkeypatch.setenv(ENV_VAR, str(tmp_path))
    assert list(library()) == ["only-one"]
    assert set(library(lib["lambert-grey"].path.parent)) == set(lib)  # explicit dir wins
    with pytest.raises(MaterialError, match="material directory not found"):
        library(tmp_path / "missing")


# --- Bad files ---

GOOD_KURT = """\
name = "NAME"
model = "kurt"
description = "test material"
source = "synthetic: test"
gamma_deg = 10.0

[params]
kd = [0.1, 0.2, 0.3]

[[params.lobes]]
ks = 1.0
F0 = 0.5
mx = 0.1
my = [0.2, 0.3, 0.4]
alpha = 0.5
"""
GOOD_WARD = """\
name = "NAME"
model = "ward"
description = "test material"
source = "synthetic: test"

[params]
rho_d = 0.1
rho_s = 0.2
ax = 0.1
ay = 0.2
"""


def _write(tmp_path, text, name="bad"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace("NAME", name))
    return path


def test_good_files_load(tmp_path):
    spec = load_material_file(_write(tmp_path, GOOD_KURT, "good"))
    assert spec.gamma_deg == 10.0 and spec.params["lobes"][0]["my"] == (0.2, 0.3, 0.4)
    ward = load_material_file(_write(tmp_path, GOOD_WARD, "good-ward"))
    assert ward.gamma_deg == 0.0  # optional, default 0
    assert ward.params["ax"] == (0.1, 0.1, 0.1)


@pytest.mark.parametrize(
    "base, old, new, needles",
    [
        # missing keys
        (GOOD_KURT, 'source = "synthetic: test"\n', "", ["missing key source"]),
        (GOOD_KURT, "alpha = 0.5\n", "", ["missing key params.lobes[0].alpha", "[0, 1]"]),
        (GOOD_WARD, "ay = 0.2\n", "", ["missing key params.ay", "(0, 1]"]),
        (GOOD_KURT, "[[params.lobes]]", "[lobes]", ["unknown key lobes", "allowed keys"]),
        # out of range
        (GOOD_KURT, "mx = 0.1", "mx = 1.5", ["params.lobes[0].mx = 1.5 is out of range (0, 1]"]),
        (
            GOOD_KURT,
            "kd = [0.1, 0.2, 0.3]",
            "kd = [0.1, -0.2, 0.3]",
            ["params.kd = [0.1, -0.2, 0.3] is out of range [0, 1]"],
        ),
        (GOOD_WARD, "rho_s = 0.2", "rho_s = nan", ["params.rho_s = nan is out of range [0, 1]"]),
        (
            GOOD_KURT,
            "gamma_deg = 10.0",
            "gamma_deg = 200",
            ["gamma_deg = 200 is out of range [-180, 180]"],
        ),
        (GOOD_KURT, "ks = 1.0", "ks = 11.0", ["params.lobes[0].ks = 11.0 is out of range [0, 10]"]),
        # wrong shape / type
        (
            GOOD_KURT,
            "F0 = 0.5",
            "F0 = [0.5, 0.5]",
            ["params.lobes[0].F0 = [0.5, 0.5] must be a number or a list of 3", "[0, 1]"],
        ),
        (GOOD_WARD, "ax = 0.1", 'ax = "rough"', ["params.ax = 'rough' must be a number", "(0, 1]"]),
        (GOOD_KURT, "gamma_deg = 10.0", "gamma_deg = true", ["gamma_deg = True must be a number"]),
        # unknown keys
        (
            GOOD_KURT,
            'model = "kurt"',
            'model = "kurt"\ncolour = "red"',
            ["unknown key colour", "allowed keys: name, model"],
        ),
        (
            GOOD_KURT,
            "alpha = 0.5",
            "alpha = 0.5\nbeta = 1",
            ["unknown key params.lobes[0].beta", "allowed keys: ks, F0, mx, my, alpha"],
        ),
        (GOOD_WARD, "ax = 0.1", "ax = 0.1\nkd = 0.5", ["unknown key params.kd"]),
        # unknown model / structural
        (
            GOOD_WARD,
            'model = "ward"',
            'model = "phong"',
            ["model = 'phong' is unknown (allowed: kurt, lambert, ward, ward-duer, ward-gmd)"],
        ),
        (GOOD_WARD, 'name = "NAME"', 'name = "other"', ["name = 'other' must equal the file name"]),
        (GOOD_WARD, "[params]", "[params\n", ["invalid TOML"]),
        (GOOD_KURT, "[[params.lobes]]\n", "", ["unknown key params.ks"]),
    ],
)
def test_bad_file_gives_one_line_error(tmp_path, base, old, new, needles):
    assert old in base
    path = _write(tmp_path, base.replace(old, new, 1))
    with pytest.raises(MaterialError) as e:
        load_material_file(path)
    msg = str(e.value)
    assert isinstance(e.value, ValueError)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: "), msg
    for needle in needles:
        assert needle in msg, msg


def test_bad_file_in_library_fails_loudly(tmp_path):
    _write(tmp_path, GOOD_WARD, "fine")
    _write(tmp_path, GOOD_WARD.replace("ax = 0.1", "ax = 0"), "broken")
    with pytest.raises(MaterialError, match=r"broken\.toml: params\.ax = 0 is out of range"):
        library(tmp_path)
