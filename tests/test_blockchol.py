"""The block-tridiagonal Cholesky of the current stiffness inverts the assembled operator
exactly."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

import jaxcrack as jc
from jaxcrack import analytic, blockchol
from jaxcrack.mechanics import free_to_full, full_to_free, mechanical_energy
from jaxcrack.solvers import hess_blocks

RIDGE = 1e-8


def _state(nx, ny, seed=0):
    lat = jc.TriangularLattice(nx, ny)
    prm = jc.Params(1e4, 1e3, 1e-2)
    u = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3)
    u = u + 1e-3 * jax.random.normal(jax.random.key(seed), (lat.num_vertices, 2))
    return lat, prm, full_to_free(lat, u)


@functools.partial(jax.jit, static_argnums=0)
def _solve(lat, k, g):
    return blockchol.apply_inverse(lat, blockchol.factorize(lat, k, RIDGE), g)


def _dense(lat, k):
    """The assembled free-dof operator with the factorisation's ridge (the reference)."""
    K = _assembled(lat, k)
    return K + RIDGE * np.max(np.diag(K)) * np.eye(K.shape[0])


def _assembled(lat, k):
    """The assembled free-dof operator by a plain loop over cells, without a ridge."""
    nf = lat.num_free_vertices
    n = 2 * nf
    K = np.zeros((n, n))
    k = np.asarray(k)
    for m, tri in enumerate(lat.cells):
        dofs = [(2 * v + c) if v < nf else -1 for v in tri for c in (0, 1)]
        for a, da in enumerate(dofs):
            for b, db in enumerate(dofs):
                if da >= 0 and db >= 0:
                    K[da, db] += k[m, a, b]
    return K


def test_inverse_is_exact_on_a_periodic_lattice():
    # ny = 3: every column of a sub-diagonal block is one of its 7 diagonals; ny = 5, 9: they
    # are sparse, and the periodic wrap puts three of the diagonals in the block's corners.
    for nx, ny in ((3, 3), (6, 5), (5, 9)):
        lat, prm, x = _state(nx, ny)
        k = jax.jit(hess_blocks(lat, prm))(x)
        K = _dense(lat, k)
        g = np.random.default_rng(nx).normal(size=x.shape[0])
        y = np.asarray(_solve(lat, k, jnp.asarray(g)))
        assert np.max(np.abs(K @ y - g)) <= 1e-12 * np.max(np.abs(g)), (nx, ny)


def test_sub_diagonal_blocks_lie_on_their_seven_diagonals():
    lat, prm, x = _state(5, 9)
    _, L = blockchol.assemble(lat, jax.jit(hess_blocks(lat, prm))(x))
    cols = blockchol._coupling_columns(lat)
    assert cols.shape == (7, 18)
    on = np.zeros(L.shape[1:], bool)
    on[np.arange(18)[None, :], cols] = True
    L = np.asarray(L)
    assert np.all(L[:, ~on] == 0)
    # ... and every one of the 7 diagonals carries a coupling.
    assert np.all(np.any(L[:, np.arange(18)[None, :], cols] != 0, axis=(0, 2)))


def test_psd_projection_equals_the_hessian_where_the_energy_is_convex():
    # In the compressed all-wet state every element Hessian is positive definite, so the
    # assembled operator is the exact Hessian of J~ and one preconditioned step is Newton's.
    lat = jc.TriangularLattice(5, 4)
    prm = jc.Params(1e4, 1e3, 1e-2)
    x = full_to_free(lat, analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3))
    phi = jnp.zeros(lat.num_cells)
    # Compiled: op-by-op, the Hessian traces would compile every primitive separately.
    H = jax.jit(jax.hessian(lambda x: mechanical_energy(lat, free_to_full(lat, x), phi, 1.0, prm)))(
        x
    )
    K = _dense(lat, jax.jit(hess_blocks(lat, prm))(x))
    np.testing.assert_allclose(K, np.asarray(H), atol=1e-8 * np.max(np.abs(K)))


def test_jit_and_vmap():
    lat, prm, x = _state(4, 4)
    k = jax.jit(hess_blocks(lat, prm))(x)  # the input; the eager path under test is y0's
    g = jnp.asarray(np.random.default_rng(1).normal(size=(3, x.shape[0])))
    f = jax.jit(lambda k: blockchol.factorize(lat, k, RIDGE))(k)
    ys = jax.vmap(lambda g: blockchol.apply_inverse(lat, f, g))(g)
    y0 = blockchol.apply_inverse(lat, blockchol.factorize(lat, k, RIDGE), g[0])
    np.testing.assert_allclose(np.asarray(ys[0]), np.asarray(y0), rtol=1e-12, atol=1e-15)


def test_refined_solve_solves_the_lightly_regularised_system():
    """refined_solve reaches SuperLU's system (ridge 1e-10 of the mean diagonal) from the 1e-8
    factorisation, which alone is off by its ridge on the soft modes; matvec is the assembled
    operator."""
    lat, prm, x = _state(6, 5)
    k = jax.jit(hess_blocks(lat, prm))(x)
    Kr = _dense(lat, k)
    K = Kr - RIDGE * np.max(np.diag(Kr)) / (1 + RIDGE) * np.eye(Kr.shape[0])
    D, L = blockchol.assemble(lat, k)
    v = np.random.default_rng(1).normal(size=x.shape[0])
    Kv = np.asarray(blockchol.matvec(D, L, jnp.asarray(v)))
    np.testing.assert_allclose(Kv, K @ v, rtol=0, atol=1e-12 * np.max(np.abs(K)))
    A = K + 1e-10 * np.mean(np.diag(K)) * np.eye(K.shape[0])
    g = jnp.asarray(np.random.default_rng(2).normal(size=x.shape[0]))
    y = jax.jit(blockchol.refined_solve, static_argnums=0)(lat, k, g, 1e-10, RIDGE)
    exact = np.linalg.solve(A, np.asarray(g))
    err, err0 = (
        np.max(np.abs(np.asarray(z) - exact)) / np.max(np.abs(exact))
        for z in (y, _solve(lat, k, g))
    )
    assert err <= 1e-8 and err < 1e-2 * err0, (err, err0)


def _embed(lat, cell_vals, cells):
    """Rank-one terms on the free dofs of ``cells``: values, dof indices (``n`` where fixed)."""
    from jaxcrack.newton import cell_free_dofs

    n = 2 * lat.num_free_vertices
    dofs = cell_free_dofs(lat)[cells]
    return np.where(dofs >= 0, cell_vals, 0.0), np.where(dofs >= 0, dofs, n).astype(np.int32)


def test_woodbury_corrections_invert_the_corrected_operator():
    """K0 plus signed rank-one terms (empty slots left over, one term and its negative that
    cancel) is inverted exactly by the corrected factorisation."""
    lat, prm, x = _state(5, 9)
    k = jax.jit(hess_blocks(lat, prm))(x)
    K0 = _dense(lat, k)
    rng = np.random.default_rng(3)
    cells = np.array([4, 17, 17, 30])
    uval, uidx = _embed(lat, rng.normal(size=(4, 6)), cells)
    sign = np.array([1.0, 1.0, -1.0, 1.0])
    uval[2] = uval[1]  # the third term cancels the second
    c = blockchol.corrected(blockchol.factorize(lat, k, RIDGE), x.shape[0], 8)
    active = np.array([True, True, True, False])  # the fourth is not added
    c = blockchol.add_corrections(lat, c, *map(jnp.asarray, (uval, uidx, sign, active)))
    assert int(c.used) == 3
    K = K0.copy()
    for r in (0,):  # the others cancel or are inactive
        v = np.zeros(x.shape[0] + 1)
        np.add.at(v, uidx[r], uval[r])
        K += np.outer(v[:-1], v[:-1])
    g = rng.normal(size=x.shape[0])
    y = np.asarray(blockchol.apply_corrected(lat, c, jnp.asarray(g)))
    assert np.max(np.abs(K @ y - g)) <= 1e-11 * np.max(np.abs(g))


def test_lowrank_refresh_equals_the_refactorised_operator():
    """auto-current's low-rank rebuild: where the factorisation had zero blocks for a few cells
    (expanded past the band then) that are now inside it, the corrected operator is the exact
    inverse of the current stiffness (each cell's block has rank <= 3, so its three terms carry
    it whole; the ridge stays that of the factorisation); where more cells changed than one
    batch holds, it refactors at the state."""
    from jaxcrack.relaxation import problem
    from jaxcrack.solvers import LOWRANK_BATCH, _band_region, _refresh_lowrank

    lat, prm, x = _state(5, 9)
    pb = problem(lat, jnp.zeros(lat.num_cells), 1.0, prm)
    slots = 3 * LOWRANK_BATCH
    opts = jc.RelaxOptions("auto-current", crawl_lowrank=slots)
    k = jax.jit(hess_blocks(lat, prm))(x)
    g = np.random.default_rng(4).normal(size=x.shape[0])
    refresh = jax.jit(lambda x, state: _refresh_lowrank(pb, x, opts, state))
    for n_changed in (3, LOWRANK_BATCH + 1):
        cells = np.arange(n_changed) * 7
        k0 = k.at[cells].set(0.0)
        r0 = _band_region(pb, x).at[cells].set(2)
        f0 = blockchol.corrected(blockchol.factorize(lat, k0, RIDGE), x.shape[0], slots)
        corr, k_now, _, done = refresh(x, (f0, k0, r0, jnp.zeros(lat.num_cells, bool)))
        y = np.asarray(blockchol.apply_corrected(lat, corr, jnp.asarray(g)))
        if n_changed <= LOWRANK_BATCH:
            assert int(corr.used) == 3 * n_changed and int(done.sum()) == n_changed
            K = _assembled(lat, k)
            K += RIDGE * np.max(np.diag(_assembled(lat, k0))) * np.eye(K.shape[0])
        else:
            assert int(corr.used) == 0 and not bool(done.any())
            np.testing.assert_array_equal(np.asarray(k_now), np.asarray(k))
            K = _dense(lat, k)
        assert np.max(np.abs(K @ y - g)) <= 1e-10 * np.max(np.abs(g)), n_changed
