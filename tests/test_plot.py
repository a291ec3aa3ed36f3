"""Smoke tests of the figures (jaxcrack.plot) on tiny lattices, and of the scripts/demo.py
wrapper (the demo itself is tested in test_cli.py)."""

import jax

jax.config.update("jax_enable_x64", True)

import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxcrack  # noqa: E402
from jaxcrack import plot  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scripts" / "demo.py"
PARAMS = dict(K=1e4, G=1e3, dgamma=1e-3)


def _png_ok(path: Path) -> None:
    assert path.is_file(), path
    assert path.stat().st_size > 1024, (path, path.stat().st_size)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def small_result():
    lat = jaxcrack.TriangularLattice(6, 6)
    params = jaxcrack.Params(**PARAMS)
    gamma = jaxcrack.random_gamma(0, lat, params.dgamma)
    return jaxcrack.simulate(lat, gamma, params, max_events=5, snapshot_every=2, progress=False)


def test_snapshot_hand_made_phi(tmp_path):
    lat = jaxcrack.TriangularLattice(8, 8)
    params = jaxcrack.Params(**PARAMS)
    p = 1.0078
    u = np.array(jaxcrack.analytic.uniaxial_displacement(lat, p, params.K, params.G))
    phi = np.zeros(lat.num_cells)
    # a short crack from the top and a dry pair across the periodic seam
    phi[[0, 1, 16, 17, 32]] = 1.0
    phi[[2 * lat.ny - 2, 2 * lat.ny - 1]] = 1.0
    fig = plot.plot_snapshot(lat, u, phi, p, params)
    paths = plot.save_figure(fig, tmp_path / "snap")
    assert [q.suffix for q in paths] == [".png", ".pdf"]
    _png_ok(paths[0])
    assert paths[1].stat().st_size > 1024
    assert paths[1].read_bytes()[:4] == b"%PDF"


def test_drawn_displacement_smooths_only_vertices_without_a_wet_cell():
    lat = jaxcrack.TriangularLattice(8, 8)
    params = jaxcrack.Params(**PARAMS)
    p = 1.0078
    u = np.array(jaxcrack.analytic.uniaxial_displacement(lat, p, params.K, params.G))
    phi = np.zeros(lat.num_cells)
    phi[lat.strip <= 1] = 1.0  # two top strips dry: rows 0 and 1 are held by no wet cell
    phi[np.flatnonzero(lat.top_cells)[3]] = 0.0  # ...but one wet island, held by dry cells only
    floating = np.arange(lat.num_vertices) // lat.ny <= 1
    drift = u.copy()
    drift[floating] += 40.0 * np.random.default_rng(0).normal(size=(2 * lat.ny, 2))
    d = plot.drawn_displacement(lat, drift, phi)
    np.testing.assert_array_equal(d[~floating], u[~floating])
    # harmonic: each floating vertex is the mean of its lattice neighbours
    c = lat.cells
    nbrs = [set() for _ in range(lat.num_vertices)]
    for tri in c:
        for a in tri:
            nbrs[a].update(int(b) for b in tri if b != a)
    for v in np.flatnonzero(floating):
        np.testing.assert_allclose(d[v], d[sorted(nbrs[v])].mean(axis=0), atol=1e-12)
    assert np.abs(d[floating]).max() <= np.abs(u[~floating]).max() + 1e-12
    # the drawn polygons of the wet cells are unchanged; the gray scale is the computed strain
    fig = plot.plot_snapshot(lat, drift, phi, p, params)
    polys = fig.axes[0].collections[0].get_paths()
    ref = plot.cell_polygons(lat, u, 5.0)
    held = np.flatnonzero(lat.strip >= 2)
    for m in held[[0, -1]]:
        np.testing.assert_allclose(polys[m].vertices[:3], ref[m], atol=1e-12)
    np.testing.assert_allclose(
        fig.axes[0].collections[0].get_array(), plot.volumetric_strain_np(lat, drift)
    )
    with pytest.raises(ValueError, match="floating must be 'smoothed' or 'computed'"):
        plot.plot_snapshot(lat, u, phi, p, params, floating="none")


def test_edge_clusters_join_cells_through_edges_only():
    """Two cells that share a vertex but no edge are two clusters; a cluster is anchored when
    one of its cells touches the fixed row; every shared edge of masked cells lies inside one
    cluster; cells outside the mask are -1."""
    from jaxcrack.drawing import edge_clusters

    lat = jaxcrack.TriangularLattice(8, 8)
    c, nbr, fixed = lat.cells, lat.neighbors, lat.fixed_vertices
    bottom = np.flatnonzero(fixed[c].any(axis=1))
    m0 = int(bottom[0])
    edge_nbrs = set(int(x) for x in nbr[m0] if x >= 0)
    hinge = [
        m
        for m in range(lat.num_cells)
        if m != m0 and m not in edge_nbrs and len(set(c[m]) & set(c[m0])) == 1
        and not fixed[c[m]].any()
    ]  # fmt: skip
    assert hinge, "the lattice has a cell meeting m0 at one vertex only"
    mask = np.zeros(lat.num_cells, bool)
    mask[[m0, hinge[0]]] = True
    label, anchored = edge_clusters(lat, mask)
    assert label[m0] != label[hinge[0]] and sorted(label[mask]) == [0, 1]
    assert anchored[m0] and not anchored[hinge[0]]
    assert np.all(label[~mask] == -1) and not anchored[~mask].any()
    # a cell and its edge neighbour: one cluster, anchored through the bottom cell
    mask[:] = False
    mask[[m0, min(edge_nbrs)]] = True
    label, anchored = edge_clusters(lat, mask)
    assert label[m0] == label[min(edge_nbrs)] == 0 and anchored[mask].all()
    # random masks: both ends of every masked shared edge carry one label
    rng = np.random.default_rng(3)
    for _ in range(5):
        mask = rng.random(lat.num_cells) < 0.6
        label, anchored = edge_clusters(lat, mask)
        a, k = np.nonzero((nbr >= 0) & mask[:, None])
        b = nbr[a, k]
        both = mask[b]
        assert np.all(label[a[both]] == label[b[both]])
        assert np.array_equal(anchored, mask & np.isin(label, label[mask & fixed[c].any(axis=1)]))
    # all cells: one anchored cluster; none: no cluster
    label, anchored = edge_clusters(lat, np.ones(lat.num_cells, bool))
    assert np.all(label == 0) and anchored.all()
    label, anchored = edge_clusters(lat, np.zeros(lat.num_cells, bool))
    assert np.all(label == -1) and not anchored.any()
    with pytest.raises(ValueError, match=r"mask must have shape \(M,\)"):
        edge_clusters(lat, np.ones(3, bool))


def test_cell_polygons_unwrap_seam_and_orientation():
    lat = jaxcrack.TriangularLattice(6, 6)
    polys = plot.cell_polygons(lat)
    # every reference triangle is drawn whole (edge 1), none spans the picture
    span = polys[..., 0].max(axis=1) - polys[..., 0].min(axis=1)
    assert np.all(span <= 1.0 + 1e-12)
    assert polys[..., 0].max() > lat.ny - 0.5  # seam cells stick out past y = ny
    # column 1 is the depth: top-surface cells have the smallest values
    depth = polys[..., 1].mean(axis=1)
    assert np.allclose(depth, lat.centroids[:, 0])


def test_volumetric_strain_np_matches_jax():
    lat = jaxcrack.TriangularLattice(6, 6)
    u = np.random.default_rng(0).normal(size=(lat.num_vertices, 2)) * 1e-3
    u[lat.fixed_vertices] = 0.0
    np.testing.assert_allclose(
        plot.volumetric_strain_np(lat, u),
        np.asarray(jaxcrack.volumetric_strain(lat, u)),
        atol=1e-15,
    )


def test_snapshot_of_run_and_curves(tmp_path, small_result):
    r = small_result
    s = r.snapshots[-1]
    _png_ok(
        plot.save_figure(plot.plot_snapshot(r.lattice, s.u, s.phi, s.p, r.params), tmp_path / "s")[
            0
        ]
    )
    _png_ok(plot.save_figure(plot.plot_drying_curves(r), tmp_path / "c", formats=("png",))[0])


def test_delta_x_single_and_many(tmp_path, small_result):
    _png_ok(plot.save_figure(plot.plot_delta_x(small_result), tmp_path / "d1", formats="png")[0])
    fig = plot.plot_delta_x([small_result, small_result], x0_max=0.5)
    _png_ok(plot.save_figure(fig, tmp_path / "d2", formats=("png",))[0])


def test_plot_into_given_axes(tmp_path, small_result):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 3))
    a, b = fig.subplots(1, 2)
    assert plot.plot_drying_curves(small_result, ax=a) is fig
    assert plot.plot_delta_x(small_result, ax=b) is fig
    _png_ok(plot.save_figure(fig, tmp_path / "both", formats=("png",))[0])


def test_snapshot_series_frames_and_movie(tmp_path, small_result):
    from PIL import Image

    r = small_result
    assert [s.event for s in r.snapshots] == [2, 4, 5]
    _png_ok(plot.save_figure(plot.plot_snapshot_series(r), tmp_path / "series", "png")[0])
    frames = plot.save_snapshot_frames(r, tmp_path / "frames")
    assert [f.name for f in frames] == ["frame-0000.png", "frame-0001.png", "frame-0002.png"]
    sizes = set()
    for f in frames:
        _png_ok(f)
        with Image.open(f) as im:
            sizes.add(im.size)
    assert len(sizes) == 1  # one size and one set of axes limits: a movie of them is steady
    gif = plot.save_snapshot_movie(r, tmp_path / "run.gif", fps=2)
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 3


def test_drying_curves_mark_the_analytic_onset(small_result):
    r = small_result
    top = r.lattice.top_cells
    pc = float(
        jaxcrack.analytic.onset_pressure(
            r.params.K, r.params.G, gamma_min=float(np.min(np.asarray(r.gamma)[top]))
        )
    )
    x_c = plot.onset_reduced_pressure(r)
    assert x_c == pytest.approx((pc - 1) / r.params.dgamma, rel=1e-12)
    ax = plot.plot_drying_curves(r).axes[0]
    vlines = [ln for ln in ax.get_lines() if np.ptp(ln.get_xdata()) == 0]
    assert any(float(ln.get_xdata()[0]) == pytest.approx(x_c) for ln in vlines)
    # the first flip lies at most one pressure step past the analytic onset
    assert 0 <= (r.events.p[0] - pc) <= float(r.params.dp) + 1e-12


def test_save_run_figures(tmp_path, small_result):
    paths = plot.save_run_figures(small_result, tmp_path / "f", formats=("png",), movie=True)
    names = sorted(p.name for p in paths)
    assert names == sorted(
        ["snapshot.png", "snapshots.png", "drying_curves.png", "delta_x.png", "snapshots.gif"]
    )
    for p in paths:
        assert p.stat().st_size > 1024


def test_80x80_snapshot_renders_in_seconds(tmp_path):
    import time

    lat = jaxcrack.TriangularLattice(80, 80)
    params = jaxcrack.Params(**PARAMS)
    p = 1.0075
    u = np.array(jaxcrack.analytic.uniaxial_displacement(lat, p, params.K, params.G))
    phi = (np.random.default_rng(0).random(lat.num_cells) < 0.05).astype(float)
    t0 = time.perf_counter()
    fig = plot.plot_snapshot(lat, u, phi, p, params)
    paths = plot.save_figure(fig, tmp_path / "big")
    assert time.perf_counter() - t0 < 30  # about 2 s here; a loop of patches takes minutes
    _png_ok(paths[0])
    assert lat.num_cells == 12640


def test_demo_script_is_the_cli_demo():
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run(
        [sys.executable, str(DEMO), "--help"], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "usage: jaxcrack demo" in proc.stdout and "--out" in proc.stdout
