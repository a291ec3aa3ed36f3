"""The L-BFGS line search must not climb (S3 diagnosis, docs/benchmarks.md).

The derivative-only strong-Wolfe search accepted any point with ``|phi'(a)| <= c2 |phi'(0)|``,
also one past a barrier, higher than the start; on the shear-band scenario S3 this made L-BFGS
raise J~ on many iterations and wander. The search now also requires a sufficient decrease.
"""

import jax
import jax.numpy as jnp
import numpy as np

import jaxcrack as jc
from jaxcrack import analytic
from jaxcrack.lbfgs import lbfgs_minimize
from jaxcrack.linesearch import derivative_line_search, wolfe_line_search
from jaxcrack.mechanics import free_to_full, full_to_free, mechanical_energy
from jaxcrack.options import RelaxOptions
from jaxcrack.solvers import preconditioner

# The run default of the Armijo slack (RelaxOptions.armijo_ftol).
FTOL = RelaxOptions().armijo_ftol


def _f(x):
    # f'(x) = -(6x - 1)(x - 1): a minimum at 1/6, a maximum at 1 with f(1) = 0.5 > f(0) = 0.
    x = x[0]
    return -x + 3.5 * x**2 - 2.0 * x**3


def test_old_search_accepts_a_maximum_new_search_does_not():
    x = jnp.zeros(1)
    g = jax.grad(_f)
    d = -g(x)
    dphi0 = jnp.vdot(g(x), d)
    a_old, g_old, _, ok_old = derivative_line_search(g, x, d, dphi0, jnp.ones(()))
    # The unit step lands on the maximum: phi'(1) = 0 passes the curvature test.
    assert bool(ok_old) and float(a_old) == 1.0 and float(_f(x + a_old * d)) == 0.5
    a, f, g_new, _, ok = wolfe_line_search(
        jax.value_and_grad(_f), g, x, d, dphi0, jnp.ones(()), _f(x), ftol=FTOL
    )
    assert bool(ok)
    assert abs(float(f) - float(_f(x + a * d))) < 1e-15 and float(f) < 0.0
    assert abs(float(jnp.vdot(g_new, d))) <= 0.9 * abs(float(dphi0))


def test_lbfgs_with_values_finds_the_minimum_not_the_maximum():
    g = jax.grad(_f)
    ident = lambda q: q  # noqa: E731
    x_old, info_old = lbfgs_minimize(g, jnp.zeros(1), 1e-12, 50, hinv=ident)
    assert bool(info_old.converged) and abs(float(x_old[0]) - 1.0) < 1e-12  # the maximum
    x, info = lbfgs_minimize(
        g,
        jnp.zeros(1),
        1e-12,
        50,
        hinv=ident,
        value_and_grad_fn=jax.value_and_grad(_f),
        armijo_ftol=FTOL,
    )
    assert bool(info.converged) and abs(float(x[0]) - 1.0 / 6.0) < 1e-10


def test_plbfgs_descends_monotonically_in_the_shear_band_regime():
    """S3 parameters (K = G = 1e3) on 10x10, one surface cell dried at the uniaxial state."""
    lat = jc.TriangularLattice(10, 10)
    prm = jc.Params(1e3, 1e3, 1e-3)
    p = 1.0178
    phi = jnp.zeros(lat.num_cells).at[4].set(1.0)
    x0 = full_to_free(lat, analytic.uniaxial_displacement(lat, p, 1e3, 1e3))

    def fun(x):
        return mechanical_energy(lat, free_to_full(lat, x), phi, p, prm)

    hinv = preconditioner(lat, p, prm)
    run = jax.jit(
        lambda k: lbfgs_minimize(
            jax.grad(fun),
            x0,
            1e-9,
            k,
            hinv=hinv,
            value_and_grad_fn=jax.value_and_grad(fun),
            armijo_ftol=FTOL,
        )
    )
    energy = jax.jit(fun)
    E = [float(energy(x0))]
    for k in range(1, 31):
        x, info = run(k)
        E.append(float(energy(x)))
    slack = FTOL * (1 + abs(E[0]))
    assert np.all(np.diff(E) <= slack), np.diff(E).max()
    u, info = jc.relax(lat, free_to_full(lat, x0), phi, p, prm, solver="plbfgs")
    assert bool(info.converged)
    assert float(mechanical_energy(lat, u, phi, p, prm)) < E[0]


def test_lbfgs_hands_back_after_crawl_limit_short_steps():
    """``crawl_limit`` (the rebuild trigger of auto-current's current-stiffness descent): an
    initial inverse Hessian 1e6 times too large makes every step about 1e-6 of its direction.
    With the limit the L-BFGS stops after that many such steps, lower in J but not converged;
    without it, it crawls on; with the exact inverse it converges at once, limit or not."""
    lam = jnp.arange(1.0, 21.0)

    def f(x):
        return 0.5 * jnp.sum(lam * x**2)

    x0 = jnp.ones(20)
    vg = jax.value_and_grad(f)

    def run(hinv, crawl_limit):
        return lbfgs_minimize(
            jax.grad(f),
            x0,
            1e-9,
            500,
            hinv=hinv,
            value_and_grad_fn=vg,
            armijo_ftol=FTOL,
            crawl_limit=crawl_limit,
        )

    x, info = run(lambda q: 1e6 * q, 3)
    assert int(info.iterations) == 3 and not bool(info.converged)
    assert float(f(x)) < float(f(x0))
    x, info = run(lambda q: 1e6 * q, 0)
    assert bool(info.converged) and int(info.iterations) > 3
    x, info = run(lambda q: q / lam, 3)
    assert bool(info.converged) and int(info.iterations) == 1


def _two_loop_reference(g, S, Y, rho, count, m, hinv):
    """The recursion over all ``m`` slots, newest to oldest and back (NumPy)."""
    newest = (count - 1) % m
    order = [(newest - j) % m for j in range(m)]
    q, alphas = g.copy(), []
    for i in order:
        alphas.append(rho[i] * (S[i] @ q))
        q = q - alphas[-1] * Y[i]
    r = hinv(q)
    for i, a in zip(order[::-1], alphas[::-1], strict=True):
        r = r + S[i] * (a - rho[i] * (Y[i] @ r))
    return -r


def test_two_loop_visits_the_stored_pairs_only_and_equals_the_full_recursion():
    """lbfgs.two_loop skips the slots not filled since the last restart (rho = 0, stale rows
    kept): the direction is the full recursion's, for every count below, at and above the
    memory, single and vmapped over lanes with different counts."""
    from jaxcrack.lbfgs import two_loop

    m, n = 7, 40
    rng = np.random.default_rng(3)
    S = rng.standard_normal((m, n))
    Y = S + 0.3 * rng.standard_normal((m, n))
    g = rng.standard_normal(n)
    scale = rng.uniform(0.5, 2.0, n)
    hinv = lambda q: scale * q  # noqa: E731

    def history(count):
        # As lbfgs_accept leaves it after a restart: stale rows, rho = 0 beyond the stored.
        return np.where(np.arange(m) < count, 1.0 / np.sum(S * Y, axis=1), 0.0)

    counts = [0, 1, 3, m - 1, m, m + 4, 3 * m]
    Sj, Yj = jnp.asarray(S), jnp.asarray(Y)
    f = jax.jit(lambda g, rho, c: two_loop(g, Sj, Yj, rho, c, m, hinv))
    for c in counts:
        rho = history(c)
        ref = _two_loop_reference(g, S, Y, rho, c, m, hinv)
        np.testing.assert_allclose(f(g, rho, c), ref, rtol=1e-12, atol=1e-12)
    rhos = jnp.stack([history(c) for c in counts])
    batched = jax.vmap(f, in_axes=(None, 0, 0))(g, rhos, jnp.asarray(counts))
    for b, c in enumerate(counts):
        np.testing.assert_array_equal(batched[b], f(g, rhos[b], c))
