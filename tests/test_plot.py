"""Smoke tests of the figures (jaxcrack.plot) and of scripts/demo.py on tiny lattices."""

import jax

jax.config.update("jax_enable_x64", True)

import csv  # noqa: E402
import json  # noqa: E402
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


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, MPLBACKEND="Agg")
    cmd = [sys.executable, str(DEMO), "--nx", "8", "--ny", "8", "--max-events", "5"]
    cmd += ["--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert str(out.resolve()) in proc.stdout
    for name in ("snapshot", "snapshots", "drying_curves", "delta_x"):
        _png_ok(out / f"{name}.png")
        assert (out / f"{name}.pdf").stat().st_size > 1024
    with open(out / "events.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 5
    assert {"index", "p", "(p-1)/dgamma", "cell", "dry", "X_0", "X_1"} <= set(rows[0])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_events"] == 5
    assert summary["stop_reason"] == "max_events"
    assert summary["parameters"]["nx"] == 8
    assert summary["versions"]["x64"] is True
    assert summary["wall_time_s"]["simulate"] > 0


def test_demo_fails_cleanly(tmp_path):
    # K + G below the hardness condition: air never invades, simulate raises ValueError
    env = dict(os.environ, MPLBACKEND="Agg")
    cmd = [sys.executable, str(DEMO), "--nx", "6", "--ny", "6", "--K", "1", "--G", "0.5"]
    cmd += ["--out", str(tmp_path / "bad"), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 1
    assert "demo: error" in proc.stderr
