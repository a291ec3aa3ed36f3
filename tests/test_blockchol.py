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
    """The assembled free-dof operator by a plain loop over cells (the reference)."""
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
    return K + RIDGE * np.max(np.diag(K)) * np.eye(n)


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
