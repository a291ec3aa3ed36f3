import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import analytic, mechanics
from jaxcrack.mechanics import smoothed_g, strain_invariants


def _field(lat, seed, scale=3e-3):
    u = scale * jax.random.normal(jax.random.key(seed), (lat.num_vertices, 2))
    return jnp.where(jnp.asarray(lat.fixed_vertices)[:, None], 0.0, u)


def test_g_numerical_is_paper_formula_for_nu2():
    b = 1e4
    x = jnp.linspace(-3e-4, 3e-4, 2001)
    paper = jnp.where(b * x < -1, -x, jnp.where(b * x > 1, 0.0, (b * x - 1) ** 2 / (4 * b)))
    assert np.allclose(smoothed_g(x, 2.0, b), paper, rtol=0, atol=1e-18)


@pytest.mark.parametrize("nu", [1.5, 2.0, 2.5, 3.0])
def test_g_is_c1_and_homogeneous_outside_band(nu):
    b = 1e4
    x = jnp.array([-2e-3, -5e-4, -1.01e-4])
    assert np.allclose(smoothed_g(x, nu, b), (-x) ** (nu - 1), rtol=1e-14)
    assert np.all(smoothed_g(jnp.array([1.01e-4, 1e-2]), nu, b) == 0)
    dg = jax.vmap(jax.grad(lambda t: smoothed_g(t, nu, b)))
    for edge in (-1.0 / b, 1.0 / b):
        h = 1e-12
        left, right = dg(jnp.array([edge - h])), dg(jnp.array([edge + h]))
        vl, vr = smoothed_g(edge - h, nu, b), smoothed_g(edge + h, nu, b)
        assert abs(float(vl - vr)) <= 4 * h * max(1.0, abs(float(left[0])))
        # the slope jump is O(h g''), g'' ~ b^(3-nu) in the band
        assert np.allclose(left, right, rtol=1e-6, atol=10 * h * b ** (3 - nu))
    band = jnp.linspace(-1 / b, 1 / b, 501)
    assert np.all(np.diff(np.asarray(smoothed_g(band, nu, b))) <= 1e-18)  # monotone
    assert np.all(np.asarray(smoothed_g(band, nu, b)) >= 0)


def test_linear_field_gives_exact_strain():
    lat = jc.TriangularLattice(5, 4)
    a, c = -2e-3, 1e-3
    x = jnp.asarray(lat.positions[:, 0]) - lat.H
    u = jnp.stack([a * x, c * x], axis=-1)
    U = jc.strain(lat, u)
    assert np.allclose(U[:, 0, 0], a, atol=1e-16)
    assert np.allclose(U[:, 0, 1], c / 2, atol=1e-16)
    assert np.allclose(U[:, 1, 0], c / 2, atol=1e-16)
    assert np.allclose(U[:, 1, 1], 0, atol=1e-16)
    tr, dev2 = strain_invariants(lat, u)
    assert np.allclose(dev2, a**2 / 2 + c**2 / 2, rtol=1e-12)


@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_uniform_state_energy_matches_eq_Ua(nu):
    lat = jc.TriangularLattice(5, 6)
    K, G, p = 1e4, 1e3, 1.003
    prm = jc.Params(K, G, 1e-3, nu=nu)
    u = analytic.uniaxial_displacement(lat, p, K, G, nu)
    phi = jnp.zeros(lat.num_cells)
    gamma = jnp.ones(lat.num_cells)
    Ua = analytic.U_a(p, K, G, nu)
    expect = lat.num_cells * lat.dV * (analytic.fe_uniaxial(p, K, G, nu) + p * (1 + Ua))
    e, g = jax.jit(
        lambda u: (
            jc.energy(lat, u, phi, p, gamma, prm),
            jax.grad(jc.mechanical_energy, argnums=1)(lat, u, phi, p, prm),
        )
    )(u)
    assert np.isclose(e, expect, rtol=1e-13)
    g = jnp.where(jnp.asarray(lat.fixed_vertices)[:, None], 0, g)
    assert float(jnp.max(jnp.abs(g))) < 1e-12


@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_gradient_matches_central_differences(nu):
    lat = jc.TriangularLattice(4, 4)
    prm = jc.Params(1e4, 1e3, 1e-3, nu=nu)
    p = 1.0
    phi = jnp.zeros(lat.num_cells).at[jnp.array([0, 5, 9])].set(1.0)
    gamma = jc.random_gamma(1, lat, 1e-3)
    u = analytic.uniaxial_displacement(lat, p, 1e4, 1e3, nu) + _field(lat, 0)

    @jax.jit
    def f(u):
        return jc.energy(lat, u, phi, p, gamma, prm)

    g = jax.jit(jax.grad(f))(u)
    h = 1e-7
    free = np.flatnonzero(~lat.fixed_vertices)
    rng = np.random.default_rng(0)
    for n in rng.choice(free, 8, replace=False):
        for a in range(2):
            e = jnp.zeros_like(u).at[n, a].set(h)
            fd = (f(u + e) - f(u - e)) / (2 * h)
            assert np.isclose(g[n, a], fd, rtol=1e-6, atol=1e-9), (n, a, g[n, a], fd)
    assert np.all(g[lat.fixed_vertices] == 0)


def test_directional_derivative_jvp():
    lat = jc.TriangularLattice(4, 5)
    prm = jc.Params(1e4, 1e3, 1e-3)
    phi = jnp.zeros(lat.num_cells).at[2].set(1.0)
    u = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3) + _field(lat, 3)
    v = _field(lat, 4, 1.0)

    def f(u):
        return jc.mechanical_energy(lat, u, phi, 1.0, prm)

    _, jv = jax.jvp(f, (u,), (v,))
    h = 1e-8
    fd = (f(u + h * v) - f(u - h * v)) / (2 * h)
    assert np.isclose(jv, fd, rtol=1e-6)


def test_translation_invariance_along_y():
    """Shifting every field by one lattice column (a symmetry of the periodic lattice)."""
    lat = jc.TriangularLattice(5, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    p = 1.0
    u = analytic.uniaxial_displacement(lat, p, 1e4, 1e3) + _field(lat, 5)
    gamma = jc.random_gamma(2, lat, 1e-3)
    phi = (jax.random.uniform(jax.random.key(7), (lat.num_cells,)) < 0.2).astype(float)
    e0 = jc.energy(lat, u, phi, p, gamma, prm)

    def roll_v(a):
        return jnp.roll(a.reshape(lat.nx, lat.ny, -1), 1, axis=1).reshape(a.shape)

    def roll_c(a):
        return jnp.roll(a.reshape(lat.nx - 1, lat.ny, 2), 1, axis=1).reshape(a.shape)

    e1 = jc.energy(lat, roll_v(u), roll_c(phi), p, roll_c(gamma), prm)
    assert np.isclose(e0, e1, rtol=1e-13)
    # A rigid y-translation of all free vertices is not a symmetry (the bottom is clamped).
    shifted = u + jnp.where(jnp.asarray(lat.fixed_vertices)[:, None], 0, jnp.array([0, 1e-3]))
    assert not np.isclose(jc.energy(lat, shifted, phi, p, gamma, prm), e0, rtol=1e-12)


def test_jit_equals_eager_and_vmap_equals_loop():
    lat = jc.TriangularLattice(4, 4)
    prm = jc.Params(1e4, 1e3, 1e-3)
    phi = jnp.zeros(lat.num_cells).at[1].set(1.0)
    gamma = jc.random_gamma(0, lat, 1e-3)
    us = jnp.stack([_field(lat, s) for s in range(3)])

    def f(u, K):
        return jc.energy(lat, u, phi, 1.0, gamma, jc.Params(K, 1e3, 1e-3))

    eager = [float(jc.energy(lat, u, phi, 1.0, gamma, prm)) for u in us]
    jitted = [float(jax.jit(f)(u, 1e4)) for u in us]
    batched = jax.vmap(f, in_axes=(0, None))(us, 1e4)
    assert np.allclose(eager, jitted, rtol=1e-14)
    assert np.allclose(eager, batched, rtol=1e-14)


def test_margins_definition():
    lat = jc.TriangularLattice(4, 4)
    u = _field(lat, 1)
    gamma = jc.random_gamma(3, lat, 1e-2)
    s = jc.margins(lat, u, 1.01, gamma)
    assert np.allclose(s, 1.01 * (1 + jc.volumetric_strain(lat, u)) - gamma, rtol=1e-15)


def test_dgrad_dK_by_autodiff():
    """The energy is differentiable in K (a traced Params leaf): compare with FD."""
    lat = jc.TriangularLattice(4, 4)
    u = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3) + _field(lat, 2)
    phi = jnp.zeros(lat.num_cells)

    def f(K):
        return jc.mechanical_energy(lat, u, phi, 1.0, jc.Params(K, 1e3, 1e-3))

    h = 1.0
    assert np.isclose(jax.grad(f)(1e4), (f(1e4 + h) - f(1e4 - h)) / (2 * h), rtol=1e-8)


# --- the custom-JVP energy against plain autodiff of the cell gather (issue 4) -----------------


def _case(nx, ny, seed, nu=2.0, frac=0.2):
    lat = jc.TriangularLattice(nx, ny)
    prm = jc.Params(1e4, 1e3, 1e-3, nu=nu)
    p = 1.004
    u = analytic.uniaxial_displacement(lat, p, 1e4, 1e3, nu) + _field(lat, seed, 1e-4)
    phi = (jax.random.uniform(jax.random.key(seed + 100), (lat.num_cells,)) < frac).astype(float)
    return lat, prm, p, u, phi


def _rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


@pytest.mark.parametrize("nx,ny", [(3, 3), (4, 5), (7, 6)])
def test_vertex_corners_is_the_incidence_of_cells(nx, ny):
    lat = jc.TriangularLattice(nx, ny)
    vc, M = lat.vertex_corners, lat.num_cells
    assert vc.shape == (lat.num_vertices, 6) and vc.dtype == np.int32
    flat = lat.cells.T.reshape(-1)  # corner-major: a*M + m
    for n in range(lat.num_vertices):
        row = vc[n]
        real = row[row < 3 * M]
        assert np.all(row[len(real) :] == 3 * M)
        assert np.array_equal(real, np.flatnonzero(flat == n))
        i = n // ny
        assert len(real) == (3 if i in (0, nx - 1) else 6)


@pytest.mark.parametrize("nx,ny", [(3, 3), (4, 5), (7, 6)])
def test_corner_invariants_match_shape_gradients(nx, ny):
    lat = jc.TriangularLattice(nx, ny)
    u = _field(lat, 11)
    tr0, dev0 = strain_invariants(lat, u)
    tr1, dev1 = mechanics._corner_invariants(*mechanics._corners(lat, u))
    assert np.allclose(tr1, tr0, rtol=0, atol=1e-15 * float(jnp.max(jnp.abs(tr0))))
    assert np.allclose(dev1, dev0, rtol=0, atol=1e-14 * float(jnp.max(dev0)))


@pytest.mark.parametrize("nu", [2.0, 1.5])
@pytest.mark.parametrize("nx,ny", [(4, 4), (7, 6)])
def test_value_and_grad_equal_plain_autodiff(nx, ny, nu):
    lat, prm, p, u, phi = _case(nx, ny, 1, nu)
    new = jax.jit(jax.value_and_grad(lambda u: jc.mechanical_energy(lat, u, phi, p, prm)))
    ref = jax.jit(
        jax.value_and_grad(lambda u: mechanics.mechanical_energy_autodiff(lat, u, phi, p, prm))
    )
    (v1, g1), (v0, g0) = new(u), ref(u)
    assert abs(float(v1 - v0)) <= 1e-13 * abs(float(v0))
    assert _rel(g1, g0) <= 1e-13
    assert np.all(g1[lat.fixed_vertices] == 0)
    # central differences on a few free components
    f = jax.jit(lambda u: jc.mechanical_energy(lat, u, phi, p, prm))
    h = 1e-7
    for n in np.flatnonzero(~lat.fixed_vertices)[:: max(1, lat.num_free_vertices // 6)]:
        for a in range(2):
            e = jnp.zeros_like(u).at[n, a].set(h)
            fd = (f(u + e) - f(u - e)) / (2 * h)
            assert np.isclose(g1[n, a], fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_hvp_and_hessian_equal_plain_autodiff(nu):
    lat, prm, p, u, phi = _case(4, 4, 2, nu)
    fnew = lambda u: jc.mechanical_energy(lat, u, phi, p, prm)  # noqa: E731
    fold = lambda u: mechanics.mechanical_energy_autodiff(lat, u, phi, p, prm)  # noqa: E731
    v = _field(lat, 3, 1.0)

    # One compiled program (op-by-op dispatch would compile every primitive of the four
    # second-derivative traces separately).
    @jax.jit
    def second_derivatives(u, v):
        h1 = jax.jvp(jax.grad(fnew), (u,), (v,))[1]
        h0 = jax.jvp(jax.grad(fold), (u,), (v,))[1]
        # reverse over reverse, and the full Hessian (forward over reverse) of a 4x4 lattice
        r1 = jax.grad(lambda u: jnp.vdot(jax.grad(fnew)(u), v))(u)
        return h1, h0, r1, jax.hessian(fnew)(u), jax.hessian(fold)(u)

    h1, h0, r1, H1, H0 = second_derivatives(u, v)
    assert _rel(h1, h0) <= 1e-12
    assert _rel(r1, h0) <= 1e-12
    assert _rel(H1, H0) <= 1e-12
    H = np.asarray(H1).reshape(2 * lat.num_vertices, -1)
    assert np.allclose(H, H.T, rtol=0, atol=1e-12 * np.abs(H).max())


def test_derivatives_in_phi_p_K_G_equal_plain_autodiff():
    """The custom JVP carries tangents of every argument, mixed second derivatives included."""
    lat, _, p, u, phi = _case(5, 4, 4)

    def make(fn):
        def f(u, phi, p, K, G):
            return fn(lat, u, phi, p, jc.Params(K, G, 1e-3))

        return f

    fnew, fold = make(jc.mechanical_energy), make(mechanics.mechanical_energy_autodiff)
    args = (u, phi, p, 1e4, 1e3)
    w = _field(lat, 5, 1.0)

    # One compiled program per energy (op-by-op dispatch would compile every primitive).
    @functools.partial(jax.jit, static_argnums=0)
    def derivatives(fn, args, w):
        u, phi, p, K, G = args
        g = jax.grad(fn, argnums=(0, 1, 2, 3, 4))(*args)
        # d(grad_u)/d(p, K, G) by forward mode, as sensitivity.py uses it
        t = [jax.jacfwd(jax.grad(fn), argnums=k)(*args) for k in (2, 3, 4)]
        # and through jax.vjp of the gradient in K (reverse over reverse)
        k = jax.grad(lambda K: jnp.vdot(jax.grad(fn)(u, phi, p, K, G), w))(K)
        return g, t, k

    (g1, t1, k1), (g0, t0, k0) = derivatives(fnew, args, w), derivatives(fold, args, w)
    for a, b in zip(g1, g0, strict=True):
        assert _rel(a, b) <= 1e-13
    for a, b in zip(t1, t0, strict=True):
        assert _rel(a, b) <= 1e-12
    assert np.isclose(k1, k0, rtol=1e-12)


def test_custom_energy_vmaps_and_jits():
    lat, prm, p, _, phi = _case(4, 4, 6)
    us = jnp.stack([_field(lat, s, 1e-4) for s in range(3)])
    Ks = jnp.array([1e4, 2e4, 5e3])

    def f(u, K):
        return jc.mechanical_energy(lat, u, phi, p, jc.Params(K, 1e3, 1e-3))

    g = jax.jit(jax.vmap(jax.grad(f)))(us, Ks)
    loop = jnp.stack([jax.grad(f)(u, K) for u, K in zip(us, Ks, strict=True)])
    assert _rel(g, loop) <= 1e-14
    v = jax.vmap(f)(us, Ks)
    ref = jnp.stack(
        [
            mechanics.mechanical_energy_autodiff(lat, u, phi, p, jc.Params(K, 1e3, 1e-3))
            for u, K in zip(us, Ks, strict=True)
        ]
    )
    assert np.allclose(v, ref, rtol=1e-13)
    # bool phi is accepted as before
    b = phi.astype(bool)
    assert np.isclose(
        jc.mechanical_energy(lat, us[0], b, p, prm),
        jc.mechanical_energy(lat, us[0], phi, p, prm),
        rtol=1e-15,
    )
