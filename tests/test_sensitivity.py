"""jaxcrack.sensitivity: implicit and envelope derivatives against closed forms and central
finite differences (docs/sensitivity.md).

Finite differences. Every FD derivative here is the 5-point central stencil
``(-f(x+2h) + 8 f(x+h) - 8 f(x-h) + f(x-2h)) / (12 h)`` with a relative step ``h = 1e-3`` for
K, G and p. Its truncation error is ``h^4 f^(5)/30 ~ 1e-12`` relative for the power laws of this
model (``U_a ~ (p/(K+G))^(1/nu)``), and its rounding error is ``~ eps_f / (h f')``: relaxations to
``max|grad| <= 1e-12`` fix ``u`` and ``tr U`` to ``~1e-14`` while ``h f'`` is ``~1e-5 |f|``, so
``~1e-9`` relative. The measured errors (printed in docs/sensitivity.md) are 1e-11 .. 3e-9;
the tests assert 1e-6, ten times tighter than the 1e-5 asked for. ``J*`` and the event pressure
are linear in ``gamma`` up to ``O(h^2)``; their gamma steps are absolute, ``1e-5``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import analytic
from jaxcrack import sensitivity as S
from jaxcrack.flip_rule import interface_masks, most_unstable
from jaxcrack.mechanics import full_to_free

LAT = jc.TriangularLattice(6, 6)
K0, G0, DG, P0 = 1e4, 1e3, 1e-3, 1.0
GTOL = 1e-12
# Plain L-BFGS: the derivatives do not depend on the solver that finds the minimum, and it
# compiles fastest (the tangent solves are preconditioned all the same).
SOLVER = "lbfgs"
H_REL = 1e-3
# A surface crack two strips deep. Cells 0, 1, 2 are all the cells around top vertex 1, so that
# vertex is bordered only by expanded dry cells: a zero-stiffness direction.
DRY = (0, 1, 2, 12, 13)
UNSUPPORTED_VERTEX = 1


def fd5(f, x, h):
    return (-f(x + 2 * h) + 8 * f(x + h) - 8 * f(x - h) + f(x - 2 * h)) / (12 * h)


def rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def prm(K=K0, G=G0, **kw):
    return jc.Params(K, G, DG, **kw)


@pytest.fixture(scope="module")
def het():
    """The heterogeneous state: a few dry cells, K = 1e4, G = 1e3, relaxed at p = 1."""
    phi = jnp.zeros(LAT.num_cells).at[jnp.array(DRY)].set(1.0)
    # The dry cells get a low resistance so that none of them wants to rewet at p = 1.
    gamma = jc.random_gamma(3, LAT, DG).at[jnp.array(DRY)].set(0.99)
    ua = analytic.uniaxial_displacement(LAT, P0, K0, G0)
    u, info = S.relaxed_state(LAT, ua, phi, P0, prm(), gtol=GTOL, solver=SOLVER, return_info=True)
    assert bool(info.converged)
    sup = np.asarray(S.supported_dofs(LAT, u, prm())) > 0
    sup_v = np.concatenate([sup[::2], np.ones(LAT.ny, bool)])
    assert not sup_v[UNSUPPORTED_VERTEX] and sup_v.sum() == LAT.num_vertices - 1
    wet_if, dry_if = map(np.asarray, interface_masks(LAT, phi))
    # Margins are observables where all three vertices of the cell are supported.
    iface = (wet_if | dry_if) & np.all(sup_v[LAT.cells], axis=1)
    wet = np.asarray(phi) == 0
    assert not bool(most_unstable(LAT, u, phi, P0, gamma)[0])  # a valid start for next-event

    def observables(uu, p):
        """Supported displacements, tr U of wet cells, margins of supported interface cells."""
        tr = jc.volumetric_strain(LAT, uu)
        s = jc.margins(LAT, uu, p, gamma)
        return jnp.concatenate([full_to_free(LAT, uu)[sup], tr[wet], s[iface]])

    def obs(K, G, p, **kw):
        uu = S.relaxed_state(LAT, u, phi, p, prm(K, G), gtol=GTOL, solver=SOLVER, **kw)
        return observables(uu, p)

    return dict(phi=phi, gamma=gamma, u=u, obs=obs, observables=observables)


# ------------------------------------------------------------------------------------------
# Uniform states: closed forms
# ------------------------------------------------------------------------------------------


def test_uniform_state_Ua_derivatives_are_analytic():
    """The relaxed all-wet state is uniaxial, u_xx = U_a (eq. Ua), for every (K, G, p), so its
    implicit derivatives are those of U_a: dU_a/dK = dU_a/dG = -U_a/(nu(K+G)), dU_a/dp =
    U_a/(nu p). Forward and reverse mode, to 1e-8 relative (measured ~1e-15)."""
    phi = jnp.zeros(LAT.num_cells)
    ua = analytic.uniaxial_displacement(LAT, P0, K0, G0)

    def strains(K, G, p):
        u = S.relaxed_state(LAT, ua, phi, p, prm(K, G), gtol=GTOL, solver=SOLVER)
        U = jc.strain(LAT, u)
        return jnp.stack([U[:, 0, 0], U[:, 1, 1], U[:, 0, 1]])

    Ua = float(analytic.U_a(P0, K0, G0))
    expect = {0: -Ua / (2 * (K0 + G0)), 1: -Ua / (2 * (K0 + G0)), 2: Ua / (2 * P0)}
    jac = jax.jacfwd(strains, argnums=(0, 1, 2))(K0, G0, P0)
    grad = jax.grad(lambda K, G, p: jnp.mean(strains(K, G, p)[0]), argnums=(0, 1, 2))(K0, G0, P0)
    for i, d in expect.items():
        J = np.asarray(jac[i])
        assert np.max(np.abs(J[0] / d - 1)) < 1e-8
        assert np.max(np.abs(J[1:])) < 1e-8 * abs(d)  # u_yy and u_xy stay 0
        assert abs(float(grad[i]) / d - 1) < 1e-8


@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_onset_pressure_derivative_is_analytic(nu):
    """eq. (air invasion condition) p (1 + U_a(p)) = 1 - dgamma by the implicit function
    theorem: dp/dtheta = -p dU_a/dtheta / (1 + (1 + 1/nu) U_a)."""
    K, G = 2e4, 3e3
    p = float(S.onset_pressure(K, G, DG, nu))
    assert p == pytest.approx(float(analytic.onset_pressure(K, G, DG, nu)), rel=1e-13)
    Ua = float(analytic.U_a(p, K, G, nu))
    den = 1.0 + (1.0 + 1.0 / nu) * Ua
    dK = -p * (-Ua / (nu * (K + G))) / den
    g = jax.grad(S.onset_pressure, argnums=(0, 1, 2))(K, G, DG, nu)
    for got, want in zip(g, (dK, dK, -1.0 / den), strict=True):
        assert float(got) == pytest.approx(want, rel=1e-8)
    gm = jax.grad(lambda gm: S.onset_pressure(K, G, nu=nu, gamma_min=gm))(1.0 - DG)
    assert float(gm) == pytest.approx(1.0 / den, rel=1e-8)
    jf = jax.jacfwd(S.onset_pressure, argnums=(0, 1))(K, G, DG, nu)
    assert [float(v) for v in jf] == pytest.approx([dK, dK], rel=1e-8)


def test_gamma_parameter_gradient_is_analytic():
    """eq. (Gamma), Gamma = K^(1/nu) dgamma / (g_nu(G/K) p^(1+1/nu)), with p the onset pressure:
    d ln Gamma/dK = 1/(nu K) + g'/g G/K^2 - (1+1/nu) p_K/p, and so on."""
    nu, K, G = 2.0, 1e4, 1e3
    p = float(S.onset_pressure(K, G, DG, nu))
    pK, pG, pdg = (float(v) for v in jax.grad(S.onset_pressure, argnums=(0, 1, 2))(K, G, DG, nu))
    x = G / K
    gx = float(analytic.g_nu(x, nu))
    dgx = (2 / (nu + 1)) ** (1 + 1 / nu) * (nu / 2) * (1 / nu) * (1 + x) ** (-1 / nu - 1)
    Gam = float(S.gamma_parameter(K, G, DG, nu=nu))
    assert Gam == pytest.approx(float(analytic.gamma_parameter(K, G, DG, nu=nu)), rel=1e-13)
    want = (
        Gam * (1 / (nu * K) + dgx / gx * G / K**2 - (1 + 1 / nu) * pK / p),
        Gam * (-dgx / gx / K - (1 + 1 / nu) * pG / p),
        Gam * (1 / DG - (1 + 1 / nu) * pdg / p),
    )
    got = jax.grad(S.gamma_parameter, argnums=(0, 1, 2))(K, G, DG)
    for a, b in zip(got, want, strict=True):
        assert float(a) == pytest.approx(b, rel=1e-8)


# ------------------------------------------------------------------------------------------
# Heterogeneous state: central finite differences
# ------------------------------------------------------------------------------------------


def test_relaxed_state_matches_finite_differences(het):
    """du*/dK, du*/dG, du*/dp (supported vertices), dtr U/dtheta (wet cells) and ds/dtheta
    (interface cells) from the implicit function theorem agree with FD to < 1e-6 relative."""
    obs = het["obs"]
    base = (K0, G0, P0)
    jac = jax.jacfwd(obs, argnums=(0, 1, 2))(*base)
    for i in range(3):

        def f(t, i=i):
            args = list(base)
            args[i] = t
            return np.asarray(obs(*args))

        fd = fd5(f, base[i], H_REL * base[i])
        assert rel_err(jac[i], fd) < 1e-6, i
    # Reverse mode (transpose of the custom linear solve) equals forward mode.
    w = jax.random.normal(jax.random.key(0), jac[0].shape)
    grad = jax.grad(lambda *a: jnp.vdot(w, obs(*a)), argnums=(0, 1, 2))(*base)
    for i in range(3):
        assert float(grad[i]) == pytest.approx(float(jnp.vdot(w, jac[i])), rel=1e-10)


def test_zero_stiffness_directions_do_not_change_observable_derivatives(het):
    """The unsupported vertex makes the Hessian singular. Masking it out (default), solving the
    singular system unmasked, or adding a ridge of 1e-10 / 1e-8 give the same derivatives of
    the observables (up to the ridge's own O(ridge) bias); only the raw tangent of the
    unsupported vertex, which no observable sees, depends on the choice."""
    u, phi, observables = het["u"], het["phi"], het["observables"]

    def f(K, G, p, **kw):
        uu = S.relaxed_state(LAT, u, phi, p, prm(K, G), gtol=GTOL, solver=SOLVER, **kw)
        return observables(uu, p), uu[UNSUPPORTED_VERTEX]

    def jac(**kw):
        return jax.jacfwd(lambda *a: f(*a, **kw), argnums=(0, 1, 2))(K0, G0, P0)

    ref, ref_raw = jac()
    assert all(np.all(np.asarray(r) == 0.0) for r in ref_raw)  # masked: tangent 0 by definition
    for kw, tol in (
        (dict(mask_unsupported=False, ridge=0.0), 1e-12),
        (dict(mask_unsupported=False, ridge=1e-10), 1e-8),
        (dict(mask_unsupported=False, ridge=1e-8), 1e-6),
    ):
        got, raw = jac(**kw)
        for i in range(3):
            assert rel_err(got[i], ref[i]) < tol, (kw, i)
        if kw["ridge"] == 0.0:
            # Unmasked, the vertex picks up a component in the null space: arbitrary, not 0.
            assert np.max(np.abs(np.asarray(raw[0]))) > 1e-9


def test_relaxed_energy_envelope_matches_finite_differences(het):
    """dJ*/dtheta = dJ~/dtheta at fixed u* (envelope theorem) for K, G, p and gamma."""
    u, phi, gamma = het["u"], het["phi"], het["gamma"]

    def J(K, G, p, gam):
        return S.relaxed_energy(LAT, u, phi, p, gam, prm(K, G), gtol=GTOL, solver=SOLVER)

    base = (K0, G0, P0)
    val, grad = jax.value_and_grad(J, argnums=(0, 1, 2, 3))(*base, gamma)
    u_star = S.relaxed_state(LAT, u, phi, P0, prm(), gtol=GTOL, solver=SOLVER)
    assert float(val) == pytest.approx(float(jc.energy(LAT, u_star, phi, P0, gamma, prm())))
    for i in range(3):

        def f(t, i=i):
            args = list(base)
            args[i] = t
            return float(J(*args, gamma))

        assert float(grad[i]) == pytest.approx(fd5(f, base[i], H_REL * base[i]), rel=1e-6)
    # Per cell: dJ*/dgamma_m = dV phi_m exactly; FD on a dry and a wet cell.
    assert np.array_equal(np.asarray(grad[3]), LAT.dV * np.asarray(phi))
    for m in (DRY[0], 20):
        fd = fd5(lambda t, m=m: float(J(*base, gamma.at[m].set(t))), float(gamma[m]), 1e-5)
        assert fd == pytest.approx(float(grad[3][m]), abs=1e-9)


@pytest.fixture(scope="module")
def event(het):
    u, phi, gamma = het["u"], het["phi"], het["gamma"]

    def ev(K=K0, G=G0, p=P0, gam=gamma):
        return S.next_event_pressure(LAT, u, phi, p, gam, prm(K, G), gtol=GTOL, solver=SOLVER)

    return ev, ev()


def test_next_event_is_the_first_instability_on_the_branch(het, event):
    ev, e = event
    phi, gamma, u = het["phi"], het["gamma"], het["u"]
    assert bool(e.found) and bool(e.converged) and not bool(e.immediate)
    assert float(e.p) > P0 and abs(float(e.margin)) < 1e-12
    assert int(e.iterations) <= 5  # the homogeneity predictor is already close
    m = int(e.cell)
    assert float(phi[m]) == 0.0  # a wet interface cell (the crack tip region)
    # Just below p*, nothing is unstable; just above, cell m is.
    for f, unstable in ((1 - 1e-9, False), (1 + 1e-9, True)):
        pp = float(e.p) * f
        uu = S.relaxed_state(LAT, u, phi, pp, prm(), gtol=GTOL, solver=SOLVER)
        any_u, cell, _ = most_unstable(LAT, uu, phi, pp, gamma)
        assert bool(any_u) == unstable
        if unstable:
            assert int(cell) == m


def test_next_event_pressure_matches_finite_differences(het, event):
    """dp*/dK, dp*/dG, dp*/dgamma_m from the implicit function theorem on
    p (1 + tr U_m(p; K, G)) = gamma_m agree with FD of the root to < 1e-6 relative."""
    ev, e = event
    gamma = het["gamma"]
    m = int(e.cell)
    # FD steps move p* by < 1e-5; the next candidate cell is >= 1e-4 (in s) behind, so the
    # critical cell does not switch inside the stencil.
    s = np.asarray(jc.margins(LAT, e.u, e.p, gamma))
    wet_if, dry_if = map(np.asarray, interface_masks(LAT, het["phi"]))
    F = np.sort(np.where(wet_if, s, np.where(dry_if, -s, -np.inf)))
    assert F[-2] < -1e-4
    grad = jax.grad(lambda K, G, p, g: ev(K, G, p, g).p, argnums=(0, 1, 2, 3))(K0, G0, P0, gamma)
    fdK = fd5(lambda t: float(ev(K=t).p), K0, H_REL * K0)
    fdG = fd5(lambda t: float(ev(G=t).p), G0, H_REL * G0)
    fdg = fd5(lambda t: float(ev(gam=gamma.at[m].set(t)).p), float(gamma[m]), 1e-5)
    assert float(grad[0]) == pytest.approx(fdK, rel=1e-6)
    assert float(grad[1]) == pytest.approx(fdG, rel=1e-6)
    assert float(grad[3][m]) == pytest.approx(fdg, rel=1e-6)
    assert float(grad[2]) == 0.0  # the starting pressure does not matter
    assert np.count_nonzero(np.asarray(grad[3])) == 1
    # Forward mode gives the same numbers. The returned state carries the total derivative
    # along the branch, so the critical margin stays at 0: ds_m/dtheta = 0.
    jf, jm = jax.jacfwd(lambda K, G: (ev(K, G).p, ev(K, G).margin), argnums=(0, 1))(K0, G0)
    assert [float(v) for v in jf] == pytest.approx([float(grad[0]), float(grad[1])], rel=1e-10)
    ds_scale = float(e.p) * 1e-2 / K0  # |p* dtr_m/dK|, tr U ~ 1e-2
    assert abs(float(jm[0])) < 1e-6 * ds_scale and abs(float(jm[1])) < 1e-6 * ds_scale


def test_immediate_event_has_the_starting_pressure(het, event):
    """If a cell is already unstable at p, the next event is at p itself: dp*/dp = 1, and K,
    G do not move it."""
    ev, e = event
    p1 = float(e.p) * (1 + 1e-7)
    e1 = ev(p=p1)
    assert bool(e1.immediate) and float(e1.p) == p1 and int(e1.cell) == int(e.cell)
    grad = jax.grad(lambda K, p: ev(K=K, p=p).p, argnums=(0, 1))(K0, p1)
    assert float(grad[0]) == 0.0 and float(grad[1]) == 1.0


# ------------------------------------------------------------------------------------------
# jit and vmap over (K, G)
# ------------------------------------------------------------------------------------------

KS = jnp.array([K0, 2e4, 8e3])
GS = jnp.array([G0, 2e3, 3e3])


def test_closed_forms_jit_vmap_equal_eager():
    def f(K, G):
        p, dp = jax.value_and_grad(S.onset_pressure, argnums=(0, 1))(K, G, DG)
        gam, dgam = jax.value_and_grad(S.gamma_parameter, argnums=(0, 1))(K, G, DG)
        return p, dp, gam, dgam

    batched = jax.jit(jax.vmap(f))(KS, GS)
    for b in range(len(KS)):
        single = f(float(KS[b]), float(GS[b]))
        for x, y in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            assert float(x[b]) == pytest.approx(float(y), rel=1e-12)


def test_relaxed_state_and_energy_jit_vmap_equal_eager(het):
    obs, u, phi, gamma = het["obs"], het["u"], het["phi"], het["gamma"]

    def f(K, G):
        o, jac = jax.jvp(lambda k, g: obs(k, g, P0), (K, G), (jnp.ones_like(K), jnp.zeros_like(G)))
        J, dJ = jax.value_and_grad(
            lambda k, g: S.relaxed_energy(
                LAT, u, phi, P0, gamma, prm(k, g), gtol=GTOL, solver=SOLVER
            ),
            argnums=(0, 1),
        )(K, G)
        return o, jac, J, dJ

    batched = jax.jit(jax.vmap(f))(KS, GS)
    for b in range(len(KS)):
        single = f(KS[b], GS[b])
        for x, y in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            assert rel_err(x[b], y) < 1e-9


def test_next_event_jit_vmap_equals_eager(event):
    ev, _ = event

    def f(K, G):
        e = ev(K, G)
        return e.p, e.cell, jax.grad(lambda k, g: ev(k, g).p, argnums=(0, 1))(K, G)

    batched = jax.jit(jax.vmap(f))(KS, GS)
    for b in range(len(KS)):
        p, cell, g = f(KS[b], GS[b])
        assert float(batched[0][b]) == pytest.approx(float(p), rel=1e-12)
        assert int(batched[1][b]) == int(cell)
        for x, y in zip(batched[2], g, strict=True):
            assert float(x[b]) == pytest.approx(float(y), rel=1e-8)


# ------------------------------------------------------------------------------------------
# Derivatives that do not exist
# ------------------------------------------------------------------------------------------


def test_flip_choice_is_not_differentiable(het):
    """The argmax flip choice raises a clear error under grad and jacfwd, not silent zeros."""
    u, phi, gamma = het["u"], het["phi"], het["gamma"]
    p1 = 1.008  # some cells are unstable here

    def flipped(K):
        uu = S.relaxed_state(LAT, u, phi, p1, prm(K), gtol=GTOL, solver=SOLVER)
        return jnp.sum(S.flip_cell(LAT, uu, phi, p1, gamma)[0])

    for transform in (jax.grad, jax.jacfwd):
        with pytest.raises(S.NotDifferentiableError, match="argmax"):
            transform(flipped)(K0)
    # Holding the choice fixed on purpose is allowed and agrees with most_unstable.
    uu = S.relaxed_state(LAT, u, phi, p1, prm(), gtol=GTOL, solver=SOLVER)
    new_phi, cell, flipped_ = S.flip_cell(LAT, jax.lax.stop_gradient(uu), phi, p1, gamma)
    any_u, ref_cell, _ = most_unstable(LAT, uu, phi, p1, gamma)
    assert bool(flipped_) == bool(any_u) and int(cell) == int(ref_cell)
    assert float(new_phi[cell]) == 1.0 - float(phi[cell])


def test_phi_is_not_differentiable(het):
    u, phi, gamma = het["u"], het["phi"], het["gamma"]

    def state(t):
        return jnp.sum(S.relaxed_state(LAT, u, phi * t, P0, prm(), gtol=GTOL, solver=SOLVER))

    def energy(t):
        return S.relaxed_energy(LAT, u, phi * t, P0, gamma, prm(), gtol=GTOL, solver=SOLVER)

    def event(t):
        return S.next_event_pressure(LAT, u, phi * t, P0, gamma, prm(), gtol=GTOL, solver=SOLVER).p

    for f in (state, energy, event):
        with pytest.raises(S.NotDifferentiableError, match="phi"):
            jax.grad(f)(1.0)
    # The event cell is an integer: JAX itself refuses to differentiate it.
    with pytest.raises(TypeError):
        jax.grad(
            lambda K: (
                S.next_event_pressure(LAT, u, phi, P0, gamma, prm(K), gtol=GTOL, solver=SOLVER).cell
            )
        )(K0)
