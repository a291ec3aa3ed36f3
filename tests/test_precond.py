import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import analytic, precond
from jaxcrack.mechanics import free_to_full, mechanical_energy


def _hvp(lat, prm, x0, phi, p):
    def f(x):
        return mechanical_energy(lat, free_to_full(lat, x), phi, p, prm)

    return lambda v: jax.jvp(jax.grad(f), (x0,), (v,))[1]


@pytest.mark.parametrize("nx,ny", [(6, 6), (7, 5), (5, 8), (3, 4)])
@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_symbol_is_exact_uniform_hessian_and_inverse_inverts(nx, ny, nu):
    lat = jc.TriangularLattice(nx, ny)
    K, G, p = 1e4, 1e3, 1.0
    prm = jc.Params(K, G, 1e-3, nu=nu)
    x0 = analytic.uniaxial_displacement(lat, p, K, G, nu)[: lat.num_free_vertices].reshape(-1)
    v = jax.random.normal(jax.random.key(0), x0.shape)

    # One compiled program per case (op-by-op dispatch would compile every primitive anew).
    @jax.jit
    def apply_both(x0, v):
        hv = _hvp(lat, prm, x0, jnp.zeros(lat.num_cells), p)(v)
        H = precond.uniform_gradient_hessian(lat, p, prm)
        fac = precond.factorize(lat, H, ridge=0.0)
        return hv, precond.apply_operator(lat, H, v), precond.apply_inverse(lat, fac, hv)

    hv, Hv, v_back = apply_both(x0, v)
    assert np.max(np.abs(Hv - hv)) < 1e-12 * np.max(np.abs(hv))
    assert np.max(np.abs(v_back - v)) < 1e-10


@functools.partial(jax.jit, static_argnums=0)
def _strip_operator(lat, u, prm, floor_weight):
    """The strip-averaged per-cell H_D of ``u`` with ``floor_weight`` times the uniform-state
    H_D at p = 1 as its floor, and that uniform H_D (one compiled program for both tests)."""
    Hc = precond.cell_gradient_hessians(lat, u, prm)
    Hu = precond.uniform_gradient_hessian(lat, 1.0, prm)
    return precond.strip_average(lat, Hc, floor_weight * Hu), Hu


def test_strip_average_of_uniform_cells_is_uniform_operator():
    lat = jc.TriangularLattice(5, 5)
    prm = jc.Params(1e4, 1e3, 1e-3)
    u = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3)
    Hs, Hu = _strip_operator(lat, u, prm, 0.0)
    assert np.allclose(Hs, Hu, rtol=1e-12, atol=1e-9)


def test_preconditioner_is_positive_definite_in_shear_band_regime():
    """Per-cell Hessians are indefinite where J~ is not convex; the PSD projection keeps P > 0."""
    lat = jc.TriangularLattice(5, 5)
    prm = jc.Params(1e3, 1e3, 1e-3)
    u = analytic.uniaxial_displacement(lat, 1.0, 1e3, 1e3)
    u = u + 3e-3 * jax.random.normal(jax.random.key(2), u.shape)
    Hs, _ = _strip_operator(lat, u, prm, 1.0)
    n = 2 * lat.num_free_vertices
    # Row k is P e_k: one vmapped, compiled application to every unit vector.
    P = np.asarray(jax.jit(jax.vmap(lambda e: precond.apply_operator(lat, Hs, e)))(jnp.eye(n)))
    assert np.allclose(P, P.T, atol=1e-9 * np.abs(P).max())
    assert np.linalg.eigvalsh(0.5 * (P + P.T)).min() > 0


@pytest.mark.parametrize("K,G", [(1e4, 1e3), (1e5, 2e4), (1e3, 1e3)])
def test_closed_form_psd_hessian_equals_projected_autodiff_hessian(K, G):
    """psd_gradient_hessians (closed form) equals the eigen-projection of jax.hessian's H_D,
    where f~_e is convex and where it is not (the shear-band case K = G has negative
    curvature, and larger strains reach the kink band of g), and at the special gradients:
    pure volume change (no deviator), uniaxial, a pure rotation, zero."""
    rng = np.random.default_rng(0)
    D = np.concatenate([rng.normal(size=(300, 2, 2)) * s for s in (1e-4, 1e-2, 0.5)])
    special = [np.eye(2) * 0.01, -np.eye(2) * 0.01, np.diag([0.01, 0.0]), [[0, 0.01], [-0.01, 0]]]
    D = jnp.asarray(np.concatenate([D, np.asarray(special, float), np.zeros((1, 2, 2))]))

    @jax.jit
    def both(D):
        def ref(d):
            return precond._psd(precond.gradient_hessian(d, K, G, 2.0, 1.0))

        raw = jax.vmap(lambda d: precond.gradient_hessian(d, K, G, 2.0, 1.0))(D)
        new = precond.psd_gradient_hessians(D, K, G, 2.0, 1.0)
        return jax.vmap(ref)(D), new, jnp.linalg.eigvalsh(raw.reshape(-1, 4, 4))[:, 0]

    ref, new, lowest = both(D)
    scale = np.max(np.abs(np.asarray(ref)), axis=(1, 2, 3, 4))
    err = np.max(np.abs(np.asarray(new - ref)), axis=(1, 2, 3, 4))
    assert np.all(err <= 1e-13 * np.maximum(scale, 1e-300)), err.max()
    if K == G:
        assert np.sum(np.asarray(lowest) < 0) > 50  # the projection was exercised


def test_default_solver_reaches_plain_lbfgs_flip_sequence():
    """The default (preconditioned) solver reaches the same local minima as plain descent."""
    for K, G in ((1e4, 1e3), (1e5, 2e4)):
        # The lattice of the suite's other default-option runs (test_invasion.py, test_io.py,
        # test_plot.py): one compiled step where they run in one process.
        lat = jc.TriangularLattice(6, 6)
        gamma = jc.random_gamma(4, lat, 1e-3)
        prm = jc.Params(K, G, 1e-3)
        a = jc.simulate(lat, gamma, prm, max_events=20, progress=False)
        b = jc.simulate(lat, gamma, prm, max_events=20, solver="lbfgs", progress=False)
        assert a.solver == jc.DEFAULT_SOLVER and a.all_converged and b.all_converged
        assert a.events.cell.tolist() == b.events.cell.tolist()
        assert a.events.p_index.tolist() == b.events.p_index.tolist()
        assert np.allclose(a.events.margin, b.events.margin, rtol=0, atol=1e-8)
        # and it is cheaper
        assert np.median(a.events.grad_evals) < np.median(b.events.grad_evals)


def test_cell_hessians_give_cells_just_past_the_band_their_in_band_block():
    """With ``window``, a cell expanded to ``1 < b tr U < 1 + window`` takes the PSD block of
    its gradient moved back to ``b tr U = 0.999`` (deviator kept); cells further out keep their
    zero block and cells in the band are unchanged."""
    from jaxcrack.mechanics import displacement_gradient

    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e5, 2e4, 1e-3)
    row = np.arange(lat.num_vertices) // lat.ny
    u = np.zeros((lat.num_vertices, 2))
    u[row <= 2, 0] -= 1e-3  # the cells between rows 2 and 3 stretch to b tr U ~ 11.5
    u = jnp.asarray(u)
    s = prm.b * np.asarray(jc.volumetric_strain(lat, u))
    stretched = s > 1.0
    assert stretched.any() and np.all(s[stretched] < 20) and np.all(np.abs(s[~stretched]) < 1)
    H0 = np.asarray(precond.cell_gradient_hessians(lat, u, prm))
    assert np.all(H0[stretched] == 0)  # no stiffness past the band
    near = np.asarray(precond.cell_gradient_hessians(lat, u, prm, window=20.0))
    far = np.asarray(precond.cell_gradient_hessians(lat, u, prm, window=5.0))
    np.testing.assert_array_equal(far, H0)
    np.testing.assert_array_equal(near[~stretched], H0[~stretched])
    D = np.asarray(displacement_gradient(lat, u))[stretched]
    tr = D[:, 0, 0] + D[:, 1, 1]
    D = D - (0.5 * (tr - 0.999 / prm.b))[:, None, None] * np.eye(2)
    ref = np.asarray(precond.psd_gradient_hessians(jnp.asarray(D), prm.K, prm.G, prm.nu, prm.b))
    np.testing.assert_allclose(near[stretched], ref, rtol=1e-12, atol=0)
    assert np.all(np.abs(near[stretched]).max(axis=(1, 2, 3, 4)) > 0)
