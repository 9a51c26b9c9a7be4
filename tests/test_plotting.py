"""Figures build for every panel type on a small placement, and the numbers they show
(sample positions, slice samples, allocation counts) agree with brute-force recounts."""

import io

import matplotlib
import numpy as np
import pytest
from matplotlib.figure import Figure

from slicejax import pipeline
from slicejax import plotting as pl
from slicejax.brdf import evaluate
from slicejax.io.sources import resolve
from slicejax.slices import Placement

PLACEMENT = Placement(e_s=40, a_s=90, min_step=2.0)


@pytest.fixture(scope="module")
def acq():
    src = resolve(material="kurt-purple-satin")
    st = pipeline.structure_for(PLACEMENT)
    state = pipeline.simulate(src.brdf, st.n0 + 150, PLACEMENT)
    return src.brdf, st, state


def _png(fig):
    assert isinstance(fig, Figure)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    assert buf.getvalue()[:4] == b"\x89PNG"


def test_subspace_figure_panels(acq):
    brdf, st, s = acq
    imgs = pl.subspace_images(40, 80, brdf=brdf, structure=st, measured=s.measured, values=s.values,
                              phi_step=15)
    assert imgs.reference.shape == imgs.reconstruction.shape == (24, 24, 3)
    smp = pl.subspace_samples(st, s.measured, 40, 80, s.step_of)
    fig = pl.subspace_figure(imgs, smp)
    titles = [a.get_title() for a in fig.axes[:3]]  # the three panels, then their colour bars
    assert titles[:2] == ["reference", "reconstruction"] and titles[2].startswith("difference (MRE")
    _png(fig)
    # reference only (a material preview) and a channel instead of the luminance
    ref_only = pl.subspace_images(20, 20, brdf=brdf, phi_step=30)
    _png(pl.subspace_figure(ref_only, channel=2))
    with pytest.raises(ValueError, match="nothing to show"):
        pl.subspace_figure(pl.SubspaceImages(0, 0, ref_only.phi, None, None))


def test_subspace_samples_match_brute_force(acq):
    _, st, s = acq
    m = np.asarray(s.measured)
    smp = pl.subspace_samples(st, m, 40, 80, s.step_of)
    got = {(round(a, 6), round(b, 6)) for a, b in zip(smp.phi_i, smp.phi_v)}
    # every lattice position of the subspace that lies on an axial (phi_v - phi_i = k a_s)
    # or diagonal (phi_i + phi_v = k a_s) slice and whose physical sample is measured
    q = st.az_t[1]
    grid = np.arange(round(360 / q)) * q
    want = set()
    for pi in grid:
        for pv in grid:
            on = (round((pv - pi) / PLACEMENT.a_s, 9) % 1 == 0) or (round((pv + pi) / PLACEMENT.a_s, 9) % 1 == 0)
            if on:
                u = st.sample_ids([[40, pi, 80, pv]])[0]
                if u >= 0 and m[u]:
                    want.add((round(pi, 6), round(pv, 6)))
    assert got == want
    assert smp.initial.sum() == len(st.points)  # every intersection is measured
    assert np.all(smp.step[smp.initial] == 0) and np.all(smp.step[~smp.initial] > 0)
    with pytest.raises(ValueError, match="not an elevation"):
        pl.subspace_samples(st, m, 30, 80)


def test_mosaic_figure(acq):
    brdf, st, s = acq
    th = st.elev
    phi = np.arange(0, 360, 30.0)
    P = len(phi)
    d = np.stack(np.meshgrid(th, th, phi, phi, indexing="ij"), -1)  # (ti, tv, pi, pv)
    dirs = d[..., [0, 2, 1, 3]].reshape(-1, 4)
    ref = evaluate(brdf, dirs).reshape(len(th), len(th), P, P, 3)
    rec = pl.reconstruct_dirs(st, s.measured, s.values, dirs).reshape(ref.shape)
    samples = {(i, j): pl.subspace_samples(st, s.measured, th[i], th[j]) for i in range(3) for j in range(3)}
    _png(pl.mosaic_figure(th, th, phi, ref, rec, samples=samples))
    _png(pl.mosaic_figure(th[:2], th, phi, reference=ref[:2]))
    # from a dense table on a grid
    from slicejax.grid import Grid

    grid = Grid(theta_step=40, phi_step=30)
    ti, tv, sub = pl.grid_subspaces(ref, grid, [0, 41], [79, 80])
    assert list(ti) == [0, 40] and list(tv) == [80, 80] and sub.shape == (2, 2, P, P, 3)
    with pytest.raises(ValueError, match="shape"):
        pl.mosaic_figure(th, th, phi[:-1], ref)


@pytest.mark.parametrize(
    "kind, kw",
    [
        ("axial", dict(theta_i=40, theta_v=40, k=2)),
        ("diagonal", dict(theta_i=40, theta_v=80, k=1)),
        ("horizontal", dict(theta_i=40, point=(0, 180))),
        ("vertical", dict(theta_v=40, point=(45, 135))),
    ],
)
def test_slice_figure_each_kind(acq, kind, kw):
    brdf, st, s = acq
    c = pl.slice_curve(st, s.measured, s.values, kind, step_of=s.step_of, brdf=brdf, n_dense=181, **kw)
    assert c.kind == kind and len(c.sample_t) >= 2
    # the samples are the material's values at the samples' own directions (the simulated
    # device measured the model exactly), and those directions are measured samples
    np.testing.assert_allclose(c.sample_values, evaluate(brdf, c.sample_dirs), rtol=1e-5, atol=1e-7)
    ids = st.sample_ids(c.sample_dirs)
    assert np.all(ids >= 0) and np.all(np.asarray(s.measured)[ids])
    # the interpolant passes through its samples (linear interpolation between them)
    at = np.array([np.interp(ts, c.t, c.interpolant[:, 0]) for ts in c.sample_t[:-1]])
    assert np.max(np.abs(at - c.sample_values[:-1, 0])) < 0.05 * np.abs(c.reference).max()
    _png(pl.slice_figure(c, log=True))


def test_slice_curve_rejects_bad_slices(acq):
    _, st, s = acq
    with pytest.raises(ValueError, match="not a slice intersection"):
        pl.slice_curve(st, s.measured, s.values, "horizontal", theta_i=40, point=(10, 10))
    with pytest.raises(ValueError, match="kind"):
        pl.slice_curve(st, s.measured, s.values, "oblique", theta_i=40, theta_v=40)
    with pytest.raises(ValueError, match="slice numbers"):
        pl.slice_curve(st, s.measured, s.values, "axial", theta_i=40, theta_v=40, k=9)


def test_allocation_counts_and_figure(acq):
    _, st, s = acq
    al = pl.allocation(st, s.measured, s.step_of)
    m = np.asarray(s.measured)
    assert al.n_initial == st.n0 and al.n_initial + al.n_adaptive == int(m.sum())
    # every adaptive sample lies on at least one slice; one on several counts for each
    total = sum(v.sum() for v in al.by_type.values())
    assert total >= al.n_adaptive
    # brute-force count of the subspace (40, 80): distinct adaptive ids on its slices
    a, b = 1, 2
    ids = set(st.az_u[a, b].ravel().tolist())
    assert al.per_subspace[a, b] == sum(1 for u in ids if m[u] and not st.initial[u])
    assert al.per_subspace[a, b] == al.per_subspace[b, a]  # reciprocity serves both
    # horizontal positions away from theta_i = 0 are distinct samples
    assert al.per_horizontal[1:].sum() <= al.by_type["horizontal"].sum() <= al.per_horizontal.sum()
    _png(pl.allocation_figure(al))


def test_render_figure():
    img = np.random.default_rng(0).uniform(size=(16, 24, 3))
    fig = pl.render_figure([("a", [img, img]), ("b", [img, img])], caption="x\ny", row_labels=["s", "p"],
                           title="t")
    _png(fig)
    with pytest.raises(ValueError, match="same number"):
        pl.render_figure([("a", [img]), ("b", [img, img])])


def test_study_figures():
    b = np.array([100, 300, 1000, 3000])
    curves = {"a_s = 20": np.array([40.0, 20, 10, np.nan]), "a_s = 36": np.array([30.0, 25, 12, 8])}
    _png(pl.mre_curves_figure([("e_s = 14", b, curves), ("a_s = 20", b, curves)],
                              se=[{"a_s = 20": np.full(4, 1.0)}, None]))
    rows = {"all": ["28/180", "20/180", "20/60", "14/36"], "- wood": ["28/180", "", "16/60", "14/36"]}
    _png(pl.placement_map_figure(b, rows, title="t"))
    with pytest.raises(ValueError, match="one placement per budget"):
        pl.placement_map_figure(b, {"x": ["28/180"]})
    fig = pl.mre_curves_figure([(f"m{i}", b, curves) for i in range(5)], ncols=2)
    assert len([ax for ax in fig.axes if ax.axison]) == 5 and len(fig.axes) == 6
    assert sum(ax.get_legend() is not None for ax in fig.axes) == 1  # several rows: first panel only
    _png(fig)
    bars = pl.mre_bars_figure([("8,911 samples", ["m1", "m2"], {"slices": np.array([3.0, np.nan]),
                                                                  "rbf": np.array([1.0, 2.0])})])
    assert len(bars.axes[0].patches) == 4
    _png(bars)
    with pytest.raises(ValueError, match="expected"):
        pl.mre_bars_figure([("x", ["m1", "m2"], {"slices": np.array([3.0])})])


# --------------------------------------------------------------------------- paper style

METHODS = ("barycentric", "rbf", "ref2", "slices")
LABELS = {"slices": "Ours (slices)", "ref2": "Ref. [2]", "barycentric": "Baryc.", "rbf": "RBF"}
BUDGETS = (1000, 8911, 18721)


def _cells():
    rng = np.random.default_rng(1)
    return [{"material": m, "method": meth, "n": n, "mre_percent": float(rng.uniform(1, 50))}
            for m in ("m1", "m2") for meth in METHODS for n in BUDGETS]


def _comparisons(size=16):
    from types import SimpleNamespace

    rng = np.random.default_rng(2)
    ref = rng.uniform(size=(size, size, 3))
    return {m: SimpleNamespace(reference=ref, test=np.clip(ref + 0.05 * k, 0, 1),
                               delta_e=rng.uniform(0, k + 1, size=(size, size)), delta_e_mean=1.0 + k,
                               psnr_db=30.0 - k)
            for k, m in enumerate(("barycentric", "rbf", "slices"))}


def _hex(c):
    from matplotlib.colors import to_hex

    return to_hex(c)


def _texts(fig):
    from matplotlib.text import Text

    fig.draw_without_rendering()  # tick labels exist once drawn
    return [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]


def test_one_colour_per_method_across_figures():
    from slicejax.plotting import style
    from slicejax.study import figures

    assert figures.METHOD_COLOURS is pl.METHOD_COLOURS is style.METHOD_COLOURS
    want = {LABELS[m]: _hex(pl.METHOD_COLOURS[m]) for m in METHODS}
    f8 = figures.fig8(_cells(), ["m1", "m2"], METHODS, LABELS, BUDGETS)
    lines = {ln.get_label(): ln for ln in f8.axes[0].get_lines() if not ln.get_label().startswith("_")}
    assert {k: _hex(v.get_color()) for k, v in lines.items()} == want
    # the method under test: thickest, on top, and dark enough to read on white (not yellow)
    ours = lines[LABELS["slices"]]
    assert ours.get_linewidth() == max(v.get_linewidth() for v in lines.values())
    assert ours.get_zorder() == max(v.get_zorder() for v in lines.values())
    r, g, b = matplotlib.colors.to_rgb(ours.get_color())
    assert 0.2126 * r + 0.7152 * g + 0.0722 * b < 0.6
    f9 = figures.fig9(_cells(), ["m1", "m2"], METHODS, LABELS, BUDGETS[1:])
    bars = {h.get_label(): _hex(h.patches[0].get_facecolor()) for h in f9.axes[0].containers}
    assert bars == want
    f10 = figures.fig10("m1", 8911, _comparisons(), LABELS)
    heads = {a.get_title(): _hex(a.title.get_color()) for a in f10.axes if a.get_title() in want}
    assert heads == {LABELS[m]: want[LABELS[m]] for m in ("barycentric", "rbf", "slices")}


def test_fig9_shows_the_ratio_to_slices():
    from slicejax.study import figures

    cells = _cells()
    f9 = figures.fig9(cells, ["m1", "m2"], METHODS, LABELS, [8911])
    assert len(f9.axes) == 2 and "ratio to Ours (slices)" in f9.axes[1].get_title()
    mre = {(c["material"], c["method"]): c["mre_percent"] for c in cells if c["n"] == 8911}
    got = {h.get_label().split(" / ")[0]: [p.get_height() for p in h.patches] for h in f9.axes[1].containers}
    for m in ("barycentric", "rbf", "ref2"):
        assert got[LABELS[m]] == pytest.approx([mre[(k, m)] / mre[(k, "slices")] for k in ("m1", "m2")])
    assert 1.0 in [ln.get_ydata()[0] for ln in f9.axes[1].get_lines()]  # parity marked


def test_every_text_is_at_least_8_pt(acq):
    from slicejax.study import figures

    b = np.array([100, 300, 1000, 3000])
    curves = {"a_s = 20": np.array([40.0, 20, 10, np.nan]), "a_s = 36": np.array([30.0, 25, 12, 8])}
    rows = {"all": ["28/180", "20/180", "20/60", "14/36"], "- wood": ["28/180", "", "16/60", "14/36"]}
    brdf, st, s = acq
    smp = pl.subspace_samples(st, s.measured, 40, 80, s.step_of)
    imgs = pl.subspace_images(40, 80, brdf=brdf, phi_step=45)
    rng = np.random.default_rng(0)
    figs = {"fig8": figures.fig8(_cells(), ["m1", "m2"], METHODS, LABELS, BUDGETS),
            "fig9": figures.fig9(_cells(), ["m1", "m2"], METHODS, LABELS, BUDGETS[1:]),
            "fig10": figures.fig10("m1", 8911, _comparisons(), LABELS),
            "curves": pl.mre_curves_figure([("x", b, curves)]),
            "placement": pl.placement_map_figure(b, rows),
            "corner": pl.corner_figure(rng.normal(size=(500, 12)), [f"p{i}" for i in range(12)]),
            "subspace": pl.subspace_figure(imgs, smp),
            "allocation": pl.allocation_figure(pl.allocation(st, s.measured, s.step_of))}
    texts = {k: _texts(f) for k, f in figs.items()}
    assert all(len(t) > 5 for t in texts.values())
    small = {k: sorted({(round(t.get_fontsize(), 1), t.get_text()[:20]) for t in ts
                        if t.get_fontsize() < pl.MIN_FONT_PT})[:3] for k, ts in texts.items()}
    assert small == {k: [] for k in figs}


def test_log_axes_label_minor_ticks_and_outliers_do_not_set_the_range():
    from matplotlib.ticker import NullFormatter

    b = np.array([1500, 2700, 4700, 8300, 14700, 26000])
    curves = {"e_s = 16": np.array([np.nan, 160.0, 27, 15, 11, 10]),
              "e_s = 28": np.array([80.0, 28, 16, 15, 15, 3000])}  # one outlier
    fig = pl.mre_curves_figure([("(b)", b, curves)], width=6.4, clip_outliers=True)
    ax = fig.axes[0]
    fig.draw_without_rendering()
    for axis in (ax.xaxis, ax.yaxis):
        assert not isinstance(axis.get_minor_formatter(), NullFormatter)
        lo, hi = sorted(axis.get_view_interval())
        labels = [t.get_text() for t in axis.get_minorticklabels() + axis.get_majorticklabels()
                  if t.get_text() and lo <= t.get_position()[axis is ax.yaxis] <= hi]
        assert len(labels) >= 4, labels  # never a lone labelled tick
    top = ax.get_ylim()[1]
    assert 160 < top < 3000 and "clipped" in ax.get_title() and "1 point above" in ax.get_title()


def test_corner_draws_every_parameter():
    names = [f"p{i}" for i in range(12)]
    fig = pl.corner_figure(np.random.default_rng(0).normal(size=(400, 12)), names, truths=np.zeros(12))
    on = [a for a in fig.axes if a.axison]
    assert len(on) == 12 * 13 // 2 and fig.dpi >= 150
    assert [a.get_xlabel() for a in on[-12:]] == names  # the bottom row names every parameter
    assert len(pl.corner_figure(np.zeros((50, 12)) + np.arange(12), names, max_params=3).axes) == 9


def test_sphere_coverage_and_backdrop():
    from slicejax.plotting.renders import on_backdrop
    from slicejax.render.scene import sphere_surface

    n = 32
    cov = pl.sphere_coverage(n)
    assert cov.sum() == pytest.approx(np.pi * n * n / 4, rel=2e-3)
    mask = np.asarray(sphere_surface(n).mask)
    assert np.all(cov[mask] > 0) and np.all(cov[~mask] < 0.5)
    assert ((cov > 0) & (cov < 1)).sum() < 4 * n  # only the silhouette is partial
    img = on_backdrop(np.where(mask[..., None], 1.0, 0.0), cov, background=0.15)
    assert np.all(img[cov == 0] == 0.15) and np.all(img[cov == 1] == 1.0)
    edge = (cov > 0) & (cov < 1)
    assert np.allclose(img[edge], (0.15 + 0.85 * cov[edge])[:, None])  # blended by coverage
