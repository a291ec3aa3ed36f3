"""Physics tests of the observables: analytic dry layers, power laws, brute-force path minima."""

import jax

jax.config.update("jax_enable_x64", True)

import math  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jaxcrack.lattice import TriangularLattice  # noqa: E402
from jaxcrack.observables import (  # noqa: E402
    Observables,
    alpha_prime,
    c_of_L,
    delta_x,
    depth_moments,
    depth_moments_unweighted,
    directed_predecessors,
    dry_fraction,
    max_depth,
    min_path,
    min_path_sums,
    observables,
)

ROW = math.sqrt(3.0) / 2.0
DV = math.sqrt(3.0) / 4.0


def _cell(ny, strip, j, up):
    """Cell index from DESIGN.md section 1, independent of the lattice tables."""
    return strip * 2 * ny + 2 * (j % ny) + int(up)


def _geometric_successors(nx, ny):
    """Deeper edge neighbours written out by hand from the vertex lists of DESIGN.md section 1.

    Down cell (i, j) borders up cells (i, j) and (i, j-1) for even i, (i, j) and (i, j+1) for
    odd i; up cell (i, j) sits on down cell (i+1, j).
    """
    succ = {}
    for i in range(nx - 1):
        for j in range(ny):
            other = j - 1 if i % 2 == 0 else j + 1
            succ[_cell(ny, i, j, False)] = [_cell(ny, i, j, True), _cell(ny, i, other, True)]
            succ[_cell(ny, i, j, True)] = [_cell(ny, i + 1, j, False)] if i + 1 < nx - 1 else []
    return succ


def _brute_force_min_sums(nx, ny, gamma):
    """Enumerate every directed path from the top by depth-first search."""
    succ = _geometric_successors(nx, ny)
    best = np.full(2 * (nx - 1), np.inf)

    def walk(m, length, total):
        total += gamma[m]
        best[length - 1] = min(best[length - 1], total)
        for n in succ[m]:
            walk(n, length + 1, total)

    for j in range(ny):
        walk(_cell(ny, 0, j, False), 1, 0.0)
    return best


def _top_layer(lat, k):
    return (lat.strip < k).astype(np.float64)


# ---------------------------------------------------------------- depth moments


@pytest.mark.parametrize("k", [1, 2, 3])
def test_dry_layer_moments_match_analytic_layer(k):
    lat = TriangularLattice(6, 5)
    h = k * ROW
    X0, X1 = depth_moments(lat, _top_layer(lat, k))
    np.testing.assert_allclose(float(X0), h, rtol=1e-13)
    np.testing.assert_allclose(float(X1), h**2 / 2, rtol=1e-13)
    # A flat front has no roughness.
    assert float(delta_x(X0, X1)) < 1e-6


@pytest.mark.parametrize("k", [1, 3])
def test_unweighted_moments_differ_by_cell_area(k):
    lat = TriangularLattice(6, 4)
    h = k * ROW
    U0, U1 = depth_moments_unweighted(lat, _top_layer(lat, k))
    np.testing.assert_allclose(float(U0), h / DV, rtol=1e-13)
    np.testing.assert_allclose(float(U1), h**2 / 2 / DV, rtol=1e-13)
    V0, V1 = depth_moments(lat, _top_layer(lat, k), weighted=False)
    assert float(V0) == float(U0) and float(V1) == float(U1)


def test_bool_mask_equals_float_mask_and_batches():
    lat = TriangularLattice(5, 4)
    rng = np.random.default_rng(0)
    phi = rng.random((3, lat.num_cells)) < 0.3
    for a, b in zip(observables(lat, phi), observables(lat, phi.astype(float)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(dry_fraction(phi)), phi.mean(axis=1), rtol=1e-15)


def test_rough_front_delta_x_is_std_of_depth():
    # Columns dried to different whole-strip depths: a front h(y) that is a step function.
    # The area-weighted moments of each column (down + up cell of a strip j) give h_j and h_j^2/2.
    lat = TriangularLattice(8, 4)
    depths = np.array([1, 3, 2, 4])  # strips per column j
    phi = np.zeros(lat.num_cells)
    for j, d in enumerate(depths):
        for i in range(d):
            phi[[_cell(lat.ny, i, j, False), _cell(lat.ny, i, j, True)]] = 1.0
    h = depths * ROW
    X0, X1 = depth_moments(lat, phi)
    np.testing.assert_allclose(float(X0), h.mean(), rtol=1e-13)
    np.testing.assert_allclose(float(X1), (h**2).mean() / 2, rtol=1e-13)
    np.testing.assert_allclose(float(delta_x(X0, X1)), h.std(), rtol=1e-12)


# ---------------------------------------------------------------- max depth


def test_max_depth_single_cell_and_all_wet():
    lat = TriangularLattice(5, 4)
    for strip, up in [(0, False), (2, True), (3, False)]:
        m = _cell(lat.ny, strip, 1, up)
        phi = np.zeros(lat.num_cells)
        phi[m] = 1.0
        depth = (strip + (2 / 3 if up else 1 / 3)) * ROW  # centroid of an equilateral cell
        np.testing.assert_allclose(float(max_depth(lat, phi)), depth / lat.H, rtol=1e-13)
    assert float(max_depth(lat, np.zeros(lat.num_cells))) == 0.0
    assert float(max_depth(lat, np.zeros(lat.num_cells, dtype=bool))) == 0.0


def test_observables_jit_equals_eager():
    lat = TriangularLattice(5, 4)
    phi = jnp.asarray(np.random.default_rng(1).random(lat.num_cells) < 0.4, dtype=float)
    eager = observables(lat, phi)
    jitted = jax.jit(observables, static_argnums=0)(lat, phi)
    assert isinstance(jitted, Observables)
    for a, b in zip(eager, jitted, strict=True):
        np.testing.assert_allclose(float(a), float(b), rtol=1e-14)
    np.testing.assert_allclose(float(eager.dry_fraction), float(jnp.mean(phi)), rtol=1e-15)


# ---------------------------------------------------------------- alpha'


@pytest.mark.parametrize("alpha", [0.5, 1.0])
def test_alpha_prime_recovers_power_law(alpha):
    X0 = np.geomspace(0.01, 3.0, 40)
    DX = 0.3 * X0**alpha
    a, se = alpha_prime(X0, DX)
    assert abs(a - alpha) < 1e-12
    assert se < 1e-10


def test_alpha_prime_uses_only_the_window():
    # Slope 0.5 below X0 = 1 and slope 2 above: only the window counts; DX = 0 points dropped.
    X0 = np.geomspace(0.01, 10.0, 60)
    DX = np.where(X0 < 1.0, 0.3 * X0**0.5, 0.3 * X0**2)
    DX[:3] = 0.0
    a, _ = alpha_prime(X0, DX, x0_max=1.0)
    assert abs(a - 0.5) < 1e-12


def test_alpha_prime_noisy_stderr_covers_truth():
    rng = np.random.default_rng(3)
    X0 = np.geomspace(0.02, 0.9, 200)
    DX = 0.3 * X0**0.7 * np.exp(0.05 * rng.standard_normal(X0.size))
    a, se = alpha_prime(X0, DX)
    assert 0 < se < 0.05
    assert abs(a - 0.7) < 4 * se


def test_alpha_prime_too_few_points():
    with pytest.raises(ValueError, match="x0_max"):
        alpha_prime([0.5, 2.0, 3.0], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="DX"):
        alpha_prime([0.5, 0.6], [0.1, 0.0])
    with pytest.raises(ValueError, match="x0_max"):
        alpha_prime([0.5, 0.6], [0.1, 0.2], x0_max=-1.0)


# ---------------------------------------------------------------- directed paths, c(L)


@pytest.mark.parametrize("nx,ny", [(4, 3), (5, 4), (6, 3)])
def test_predecessors_are_shallower_edge_neighbours(nx, ny):
    lat = TriangularLattice(nx, ny)
    pred, top = directed_predecessors(lat)
    M = lat.num_cells
    x = lat.centroids[:, 0]
    np.testing.assert_array_equal(top, lat.top_cells)
    for m in range(M):
        for p in pred[m][pred[m] < M]:
            assert p in lat.neighbors[m]
            assert x[p] < x[m]
            assert lat.depth_level[p] == lat.depth_level[m] - 1
    # Same graph as the one written out by hand from the vertex lists.
    succ = _geometric_successors(nx, ny)
    expected = {m: sorted(p for p in succ if m in succ[p]) for m in range(M)}
    got = {m: sorted(int(p) for p in pred[m] if p < M) for m in range(M)}
    assert got == expected


@pytest.mark.parametrize("nx,ny,seed", [(4, 3, 0), (5, 4, 1), (5, 4, 2), (6, 5, 3)])
def test_min_path_sums_match_brute_force(nx, ny, seed):
    lat = TriangularLattice(nx, ny)
    gamma = np.random.default_rng(seed).uniform(0.9, 1.1, lat.num_cells)
    S = np.asarray(min_path_sums(lat, gamma))
    assert S.shape == (2 * (nx - 1),)
    np.testing.assert_allclose(S, _brute_force_min_sums(nx, ny, gamma), rtol=0, atol=1e-12)


@pytest.mark.parametrize("nx,ny", [(4, 3), (5, 4)])
def test_c_of_L_matches_brute_force_and_c1(nx, ny):
    lat = TriangularLattice(nx, ny)
    dg = 0.01
    gamma = np.random.default_rng(7).uniform(1 - dg, 1 + dg, lat.num_cells)
    c = np.asarray(c_of_L(lat, gamma, dg))
    L = np.arange(1, 2 * (nx - 1) + 1)
    expected = (_brute_force_min_sums(nx, ny, gamma) / L - 1 + dg) / dg
    np.testing.assert_allclose(c, expected, rtol=0, atol=1e-12)
    c1 = (gamma[lat.top_cells].min() - 1 + dg) / dg
    np.testing.assert_allclose(c[0], c1, rtol=0, atol=1e-12)
    # Uniform gamma in [1 - dg, 1 + dg] keeps the mean of any path inside, so 0 <= c <= 2.
    assert np.all((c >= 0) & (c <= 2))


def test_c_of_L_uniform_and_planted_path():
    lat = TriangularLattice(6, 5)
    dg = 1e-3
    # Uniform gamma = 1: every path costs the same, c(L) = 1.
    c = np.asarray(c_of_L(lat, np.ones(lat.num_cells), dg))
    np.testing.assert_allclose(c, 1.0, rtol=0, atol=1e-12)
    # A zig-zag crack path at the weakest value 1 - dg in a field at 1 + dg: c(L) = 0 for all L.
    gamma = np.full(lat.num_cells, 1 + dg)
    succ = _geometric_successors(lat.nx, lat.ny)
    m = _cell(lat.ny, 0, 2, False)
    planted = [m]
    while succ[m]:
        m = succ[m][len(planted) % len(succ[m])]
        planted.append(m)
    assert len(planted) == 2 * (lat.nx - 1)
    gamma[planted] = 1 - dg
    np.testing.assert_allclose(np.asarray(c_of_L(lat, gamma, dg)), 0.0, atol=1e-10)
    for L in (1, 4, len(planted)):
        np.testing.assert_array_equal(min_path(lat, gamma, L), planted[:L])


def test_min_path_is_directed_and_optimal():
    lat = TriangularLattice(6, 4)
    gamma = np.random.default_rng(11).uniform(0.9, 1.1, lat.num_cells)
    S = np.asarray(min_path_sums(lat, gamma))
    x = lat.centroids[:, 0]
    for L in range(1, 2 * (lat.nx - 1) + 1):
        path = min_path(lat, gamma, L)
        assert path.shape == (L,)
        assert lat.top_cells[path[0]]
        for a, b in zip(path[:-1], path[1:], strict=True):
            assert b in lat.neighbors[a] and x[b] > x[a]
        np.testing.assert_allclose(gamma[path].sum(), S[L - 1], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="L"):
        min_path(lat, gamma, 2 * (lat.nx - 1) + 1)


def test_c_of_L_vmap_equals_loop_and_jit_equals_eager():
    lat = TriangularLattice(5, 4)
    dg = 0.05
    gammas = jnp.asarray(np.random.default_rng(5).uniform(1 - dg, 1 + dg, (3, lat.num_cells)))
    batched = jax.vmap(lambda g: c_of_L(lat, g, dg))(gammas)
    looped = jnp.stack([c_of_L(lat, g, dg) for g in gammas])
    np.testing.assert_allclose(np.asarray(batched), np.asarray(looped), rtol=0, atol=1e-14)
    jitted = jax.jit(c_of_L, static_argnums=0)
    for g in gammas:
        np.testing.assert_allclose(
            np.asarray(jitted(lat, g, dg)), np.asarray(c_of_L(lat, g, dg)), rtol=0, atol=1e-14
        )


def test_c_of_L_rejects_bad_dgamma():
    lat = TriangularLattice(4, 3)
    with pytest.raises(ValueError, match="dgamma"):
        c_of_L(lat, np.ones(lat.num_cells), 0.0)
