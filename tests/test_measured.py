"""RGL measured BRDFs: the tensor_file reader and the JAX evaluator against Mitsuba 3.

Mitsuba's `measured` plugin (mitsuba==3.9.1, variant scalar_rgb) is the independent
oracle. Its `eval(ctx, si, wo)` returns the BSDF times `cos θ(wo)`, with the tables
parameterised by `si.wi`. `test_cosine_and_roles` checks that this is the right reading
of it: the evaluator is taken as `f(ωi, ωv) = eval(si.wi = ωi, wo = ωv) / cos θv`, which
makes diffuse materials reciprocal, and swapping the roles does not reproduce Mitsuba.

Mitsuba is slow one point at a time (~30 µs), so its values are computed once per file
and cached under `tests/.cache/` (git-ignored), keyed by the file's sha256, the seed, the
number of points and Mitsuba's version.
"""

from __future__ import annotations

import hashlib
import struct
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import RGL_DIR

from slicejax.brdf import evaluate
from slicejax.io.bsdf import BSDFFormatError, load_bsdf, read_tensor_file
from slicejax.measured import RGLMeasured

CACHE = Path(__file__).resolve().parent / ".cache" / "mitsuba_measured"
RGL_FILES = sorted(RGL_DIR.glob("*.bsdf"))
SEED = 20181204
N_UNIFORM, N_SPECULAR = 10_000, 2_000
THETA_MAX = np.deg2rad(85.0)

# The acceptance criterion: relative difference < 1e-3 where Mitsuba's value exceeds 1e-3
# of the file's maximum over the test points. Mitsuba computes in float32 (relative
# rounding ~1e-7, amplified by steep lobes to ~1e-4 at worst on these files), so a
# real transcription error (a wrong index or weight) shows up far above 1e-3.
REL_TOL = 1e-3
REL_FLOOR = 1e-3

_DTYPE_CODES = {
    np.dtype(np.uint8): 1,
    np.dtype(np.uint32): 5,
    np.dtype(np.float32): 10,
    np.dtype(np.float64): 11,
}


@eqx.filter_jit
def _batch(brdf: RGLMeasured, dirs: jax.Array) -> jax.Array:
    return jax.vmap(brdf)(dirs)


def _directions(seed: int) -> np.ndarray:
    """Direction pairs (N, 4) in radians: uniform θ in [0, 85°] and φ, plus pairs near the
    mirror configuration so that the specular peaks of glossy materials are tested."""
    rng = np.random.default_rng(seed)
    n, m = N_UNIFORM, N_SPECULAR
    uni = np.stack(
        [
            rng.uniform(0, THETA_MAX, n),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0, THETA_MAX, n),
            rng.uniform(-np.pi, np.pi, n),
        ],
        axis=1,
    )
    ti = rng.uniform(0, THETA_MAX, m)
    pi = rng.uniform(-np.pi, np.pi, m)
    tv = np.clip(ti + np.deg2rad(rng.uniform(-8, 8, m)), 0, THETA_MAX)
    pv = np.angle(np.exp(1j * (pi + np.pi + np.deg2rad(rng.uniform(-15, 15, m)))))
    return np.concatenate([uni, np.stack([ti, pi, tv, pv], axis=1)])


def _vec(theta: float, phi: float) -> tuple[float, float, float]:
    st = np.sin(theta)
    return (st * np.cos(phi), st * np.sin(phi), np.cos(theta))


def _mitsuba():
    mi = pytest.importorskip(
        "mitsuba", reason="Mitsuba 3 (pip install mitsuba==3.9.1) is the reference"
    )
    mi.set_variant("scalar_rgb")
    return mi


def _mitsuba_eval(path: Path, dirs: np.ndarray, swap: bool = False) -> np.ndarray:
    """Mitsuba's raw `eval` (N, 3): `si.wi` = (θi, φi), `wo` = (θv, φv); `swap` exchanges
    them. Cached on disk."""
    mi = _mitsuba()
    sha = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    digest = hashlib.sha256(dirs.tobytes()).hexdigest()[:8]
    key = f"{sha}_{digest}_{len(dirs)}_{'swap' if swap else 'ref'}_mi{mi.__version__}.npy"
    cached = CACHE / key
    if cached.exists():
        return np.load(cached)
    bsdf = mi.load_dict({"type": "measured", "filename": str(path)})
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    out = np.empty((len(dirs), 3), dtype=np.float64)
    for k, (ti, pi, tv, pv) in enumerate(dirs):
        (a_t, a_p), (b_t, b_p) = ((tv, pv), (ti, pi)) if swap else ((ti, pi), (tv, pv))
        si.wi = mi.Vector3f(*_vec(a_t, a_p))
        value = bsdf.eval(ctx, si, mi.Vector3f(*_vec(b_t, b_p)))
        out[k] = (value[0], value[1], value[2])
    CACHE.mkdir(parents=True, exist_ok=True)
    np.save(cached, out)
    return out


def _compare(brdf: RGLMeasured, path: Path, dirs: np.ndarray) -> dict:
    """Ours vs Mitsuba's `eval / cos θv` (clamped at 0, as the evaluator clamps)."""
    raw = _mitsuba_eval(path, dirs)
    ref = np.maximum(raw, 0.0) / np.cos(dirs[:, 2:3])
    ours = np.asarray(_batch(brdf, jnp.asarray(dirs)))
    peak = ref.max()
    mask = ref > REL_FLOOR * peak
    rel = np.abs(ours - ref)[mask] / ref[mask]
    return {
        "max_rel": float(rel.max()),
        "median_rel": float(np.median(rel)),
        "n_compared": int(mask.sum()),
        "max_abs_below": float(np.abs(ours - ref)[~mask].max(initial=0.0) / peak),
    }


def _report(name: str, stats: dict) -> None:
    print(
        f"\n{name}: max rel {stats['max_rel']:.2e}, median rel {stats['median_rel']:.1e} "
        f"over {stats['n_compared']} values (of {3 * (N_UNIFORM + N_SPECULAR)}); "
        f"max |diff| below the floor {stats['max_abs_below']:.1e} of the peak"
    )


# -- (a) every RGL file against Mitsuba --------------------------------------------------


@pytest.mark.parametrize("path", RGL_FILES, ids=[p.stem for p in RGL_FILES])
def test_matches_mitsuba(path: Path):
    stats = _compare(load_bsdf(path), path, _directions(SEED))
    _report(path.stem, stats)
    assert stats["n_compared"] > 100
    assert stats["max_rel"] < REL_TOL
    # Below the floor the values must still agree in absolute terms (float32 rounding).
    assert stats["max_abs_below"] < 1e-6


def test_cosine_and_roles():
    """Which direction is which, and where the cosine is, decided from the data."""
    path = RGL_DIR / "paper_white_rgb.bsdf"
    if not path.exists():
        pytest.skip(f"{path} not available")
    dirs = _directions(SEED)[:2000]
    brdf = load_bsdf(path)
    ours = np.asarray(_batch(brdf, jnp.asarray(dirs)))
    swapped = dirs[:, [2, 3, 0, 1]]
    ours_rev = np.asarray(_batch(brdf, jnp.asarray(swapped)))
    raw_swapped_roles = _mitsuba_eval(path, dirs, swap=True)

    # Reciprocity holds for the measured white paper to a few percent (measurement noise)
    # with the cosine of ωv divided out; dividing by cos θi instead breaks it by the
    # ratio of the cosines (median |log| ≈ 0.6 on these points).
    log_ratio = np.log(ours[:, 1] / ours_rev[:, 1])
    assert np.median(np.abs(log_ratio)) < 0.05
    wrong = ours * np.cos(dirs[:, 2:3]) / np.cos(dirs[:, 0:1])
    wrong_rev = ours_rev * np.cos(dirs[:, 0:1]) / np.cos(dirs[:, 2:3])
    assert np.median(np.abs(np.log(wrong[:, 1] / wrong_rev[:, 1]))) > 0.3

    # With the roles swapped (si.wi = ωv) Mitsuba does not reproduce the evaluator: the
    # tables are parameterised by the light, and the data are not exactly reciprocal.
    alt = np.maximum(raw_swapped_roles, 0.0) / np.cos(dirs[:, 0:1])
    rel = np.abs(ours - alt) / np.maximum(alt, 1e-12)
    assert np.median(rel) > 10 * REL_TOL


# -- anisotropic layout: synthetic files ---------------------------------------------------


def _write_tensor_file(path: Path, fields: dict[str, np.ndarray]) -> None:
    """Minimal Mitsuba tensor_file writer (little-endian, payloads after the header)."""
    arrays = {k: np.ascontiguousarray(v) for k, v in fields.items()}
    header_size = 18 + sum(2 + len(k.encode()) + 2 + 1 + 8 + 8 * v.ndim for k, v in arrays.items())
    header = bytearray(b"tensor_file\x00" + struct.pack("<BBI", 1, 0, len(arrays)))
    payload = bytearray()
    for name, a in arrays.items():
        offset = header_size + len(payload)
        raw = name.encode()
        header += struct.pack("<H", len(raw)) + raw
        header += struct.pack("<HBQ", a.ndim, _DTYPE_CODES[a.dtype], offset)
        header += struct.pack(f"<{a.ndim}Q", *a.shape)
        payload += a.astype(a.dtype.newbyteorder("<")).tobytes()
    assert len(header) == header_size
    path.write_bytes(bytes(header) + bytes(payload))


def _anisotropic_fields(base: Path, reduction: int, vary: bool) -> dict[str, np.ndarray]:
    """An anisotropic layout built from an isotropic file: `phi_i` over 2π/reduction.

    With `vary=False` every φi slice is the isotropic table (so the φi interpolation is
    trivial); with `vary=True` the slices differ (VNDF rows rolled, RGB scaled per slice,
    NDF varying with u_φ) so that every interpolation and index is exercised.
    """
    f = read_tensor_file(base)
    n_phi = 5 if reduction == 1 else 3
    phi_i = np.linspace(-np.pi, -np.pi + 2 * np.pi / reduction, n_phi).astype(np.float32)

    def tile(a: np.ndarray) -> np.ndarray:
        return np.repeat(a, n_phi, axis=0)

    vndf, lum, rgb, ndf = tile(f["vndf"]), tile(f["luminance"]), tile(f["rgb"]), f["ndf"]
    if vary:
        h = vndf.shape[-2]
        for k in range(n_phi):
            vndf[k] = np.roll(vndf[k], k * h // 7, axis=-2)
            rgb[k] *= np.float32(1.0 + 0.3 * k)
        rows = 1.0 + 0.2 * np.sin(2 * np.pi * np.arange(9) / 8)[:, None]
        ndf = (np.repeat(ndf[:1], 9, axis=0) * rows).astype(np.float32)
    return {
        **{k: f[k] for k in ("version", "description", "theta_i", "sigma", "jacobian")},
        "phi_i": phi_i,
        "ndf": ndf,
        "vndf": vndf,
        "luminance": lum,
        "rgb": rgb,
    }


ANISO_BASE = RGL_DIR / "cc_ibiza_sunset_rgb.bsdf"


def test_anisotropic_tiled_matches_isotropic(tmp_path: Path):
    """With identical slices, the anisotropic path sees the half vector's absolute φ where
    the isotropic one sees φh − φi: the two agree when φi = 0, and in general at the pair
    (ωi0, ωv0) with ωi0 = (θi, 0) and the same half vector h (so ωv0 = reflect(ωi0, h)),
    after the foreshortening cos θv is put back in."""
    if not ANISO_BASE.exists():
        pytest.skip(f"{ANISO_BASE} not available")
    path = tmp_path / "tiled.bsdf"
    _write_tensor_file(path, _anisotropic_fields(ANISO_BASE, reduction=1, vary=False))
    aniso, iso = load_bsdf(path), load_bsdf(ANISO_BASE)
    assert not aniso.isotropic and aniso.reduction == 1 and iso.isotropic

    dirs = _directions(SEED)[:4000]
    at_zero = dirs.copy()
    at_zero[:, 1] = 0.0
    a, b = (
        np.asarray(_batch(aniso, jnp.asarray(at_zero))),
        np.asarray(_batch(iso, jnp.asarray(at_zero))),
    )
    # Same arithmetic on the same numbers up to the order of a few float64 operations.
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * b.max())

    wi = np.stack(_vec(dirs[:, 0], dirs[:, 1]), axis=1)
    wv = np.stack(_vec(dirs[:, 2], dirs[:, 3]), axis=1)
    h = (wi + wv) / np.linalg.norm(wi + wv, axis=1, keepdims=True)
    wi0 = np.stack(_vec(dirs[:, 0], 0.0 * dirs[:, 1]), axis=1)
    wv0 = 2 * np.sum(wi0 * h, axis=1, keepdims=True) * h - wi0
    keep = wv0[:, 2] > 0.05
    dirs0 = np.stack(
        [
            dirs[:, 0],
            0.0 * dirs[:, 0],
            np.arccos(np.clip(wv0[:, 2], -1, 1)),
            np.arctan2(wv0[:, 1], wv0[:, 0]),
        ],
        axis=1,
    )
    # All 4000 rows (same shape, no recompile); only those above the horizon compared.
    lhs = np.asarray(_batch(aniso, jnp.asarray(dirs)))[keep] * wv[keep, 2:3]
    rhs = np.asarray(_batch(iso, jnp.asarray(dirs0)))[keep] * wv0[keep, 2:3]
    # The half vector is recomputed from ωv0 (rounding ~1e-16), through sqrt(θ) warps.
    np.testing.assert_allclose(lhs, rhs, rtol=1e-7, atol=1e-10 * rhs.max())


@pytest.mark.parametrize("reduction", [1, 2, 4])
def test_anisotropic_matches_mitsuba(tmp_path: Path, reduction: int):
    if not ANISO_BASE.exists():
        pytest.skip(f"{ANISO_BASE} not available")
    # Cached by content (sha256), which is deterministic, so tmp_path does not matter.
    path = tmp_path / f"aniso_r{reduction}.bsdf"
    _write_tensor_file(path, _anisotropic_fields(ANISO_BASE, reduction=reduction, vary=True))
    brdf = load_bsdf(path)
    assert not brdf.isotropic and brdf.reduction == reduction
    stats = _compare(brdf, path, _directions(SEED + reduction))
    _report(f"synthetic anisotropic, reduction {reduction}", stats)
    assert stats["n_compared"] > 100
    assert stats["max_rel"] < REL_TOL
    assert stats["max_abs_below"] < 1e-6


# -- (b) bad input ---------------------------------------------------------------------------


@pytest.fixture
def good_file() -> Path:
    path = RGL_DIR / "paper_white_rgb.bsdf"
    if not path.exists():
        pytest.skip(f"{path} not available")
    return path


def _error(path: Path) -> str:
    with pytest.raises(BSDFFormatError) as info:
        load_bsdf(path)
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    return message


def test_truncated_payload(tmp_path: Path, good_file: Path):
    path = tmp_path / "truncated.bsdf"
    path.write_bytes(good_file.read_bytes()[:100_000])
    assert "payload of field" in _error(path) and "truncated" in _error(path)


def test_truncated_header(tmp_path: Path, good_file: Path):
    path = tmp_path / "short.bsdf"
    path.write_bytes(good_file.read_bytes()[:60])
    assert "header truncated" in _error(path)
    path.write_bytes(b"tensor_f")
    assert "header truncated" in _error(path)


def test_foreign_file(tmp_path: Path):
    path = tmp_path / "image.bsdf"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
    assert "not a Mitsuba tensor_file" in _error(path)


def test_missing_file(tmp_path: Path):
    assert "cannot read" in _error(tmp_path / "absent.bsdf")


def test_missing_field_and_wrong_shape(tmp_path: Path, good_file: Path):
    fields = read_tensor_file(good_file)
    path = tmp_path / "no_vndf.bsdf"
    _write_tensor_file(path, {k: v for k, v in fields.items() if k != "vndf"})
    assert "missing field(s) vndf" in _error(path)

    bad = dict(fields, rgb=fields["rgb"][:, :5])
    _write_tensor_file(path, bad)
    message = _error(path)
    assert "field 'rgb'" in message and "expected (1, 8, 3, N, N)" in message

    bad = dict(fields, theta_i=fields["theta_i"].astype(np.float64))
    _write_tensor_file(path, bad)
    assert "expected float32" in _error(path)

    bad = dict(fields, jacobian=np.zeros(3, dtype=np.uint8))
    _write_tensor_file(path, bad)
    assert "field 'jacobian'" in _error(path)


def test_reader_round_trip(tmp_path: Path, good_file: Path):
    fields = read_tensor_file(good_file)
    assert fields["rgb"].shape == (1, 8, 3, 32, 32) and fields["rgb"].dtype == np.float32
    assert bytes(fields["description"]).decode() == "White A4 paper (160 gsm)"
    path = tmp_path / "copy.bsdf"
    _write_tensor_file(path, fields)
    again = read_tensor_file(path)
    assert again.keys() == fields.keys()
    for k in fields:
        np.testing.assert_array_equal(again[k], fields[k])


# -- (c) jit vs eager, vmap vs loop ------------------------------------------------------------


def test_jit_matches_eager(good_file: Path):
    brdf = load_bsdf(good_file)
    dirs = jnp.asarray(_directions(SEED)[:64])
    # Eager (op by op, no jit) is slow to dispatch the first time: one batch only.
    eager = jax.vmap(brdf)(dirs)
    jitted = jax.jit(jax.vmap(brdf))(dirs)
    single = jax.jit(lambda d: brdf(d))
    looped = jnp.stack([single(d) for d in dirs[:16]])
    # The same float64 operations; XLA fusion may only reorder a few roundings.
    np.testing.assert_allclose(jitted, eager, rtol=1e-12, atol=0)
    np.testing.assert_allclose(looped, jitted[:16], rtol=1e-12, atol=0)
    below = jnp.array([[1.2, 0.3, 1.7, 0.1], [1.7, 0.0, 0.2, 0.0]])  # θv or θi > 90°
    assert np.all(np.asarray(_batch(brdf, below)) == 0.0)


# -- (d) throughput ----------------------------------------------------------------------------


def test_throughput_1e6(good_file: Path):
    """Time `slicejax.brdf.evaluate` at 1e6 direction pairs (float64 in the tests)."""
    brdf = load_bsdf(good_file)
    rng = np.random.default_rng(0)
    n = 10**6
    dirs_deg = np.column_stack(
        [
            rng.uniform(0, 85, n),
            rng.uniform(0, 360, n),
            rng.uniform(0, 85, n),
            rng.uniform(0, 360, n),
        ]
    )
    chunk = n // 4
    evaluate(brdf, dirs_deg[:chunk], chunk=chunk)  # compile for the chunk shape
    t0 = time.perf_counter()
    out = evaluate(brdf, dirs_deg, chunk=chunk)
    dt = time.perf_counter() - t0
    print(
        f"\nRGLMeasured: 1e6 points in {dt:.2f} s ({1e6 / dt:.3g} points/s, "
        f"{jnp.zeros(()).dtype}, {jax.devices()[0].platform})"
    )
    assert out.shape == (10**6, 3) and np.all(np.isfinite(out))
