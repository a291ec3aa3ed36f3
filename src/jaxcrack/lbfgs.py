"""L-BFGS on a gradient, with the derivative-driven line search of :mod:`jaxcrack.linesearch`.

The in-house quasi-Newton solver behind ``"lbfgs"``, ``"plbfgs"``, ``"plbfgs-strip"``,
``"plbfgs-restart"`` and the first and last stages of ``"auto"``. It runs under ``jit`` and
``vmap``; a preconditioner ``hinv`` replaces the scaled identity of the two-loop recursion.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .contract import inf_norm, relax_info
from .linesearch import wolfe_line_search

__all__ = [
    "MEMORY",
    "LBFGSState",
    "lbfgs_init",
    "lbfgs_running",
    "lbfgs_iteration",
    "not_descent",
    "lbfgs_direction",
    "lbfgs_update",
    "lbfgs_accept",
    "lbfgs_info",
    "lbfgs_minimize",
    "two_loop",
]

# Stored curvature pairs.
MEMORY = 10

# A step shorter than this fraction of the quasi-Newton step counts towards ``crawl_limit``.
CRAWL_STEP = 1e-3


class LBFGSState(NamedTuple):
    """The iterate of :func:`lbfgs_minimize` (a pytree of fixed shapes, so a caller may keep it
    between calls, as the per-lane machine of :mod:`jaxcrack.machine` does).

    x, g: ``(n,)`` point and gradient; f: ``J~`` (0 without ``value_and_grad_fn``); S, Y:
    ``(memory, n)`` curvature pairs, rho ``(memory,)``; count: stored pairs (0: restart);
    it, nge: iterations and gradient evaluations so far; stalled: a failed search from a fresh
    start; short: consecutive short steps (``crawl_limit``)."""

    x: jax.Array
    f: jax.Array
    g: jax.Array
    S: jax.Array
    Y: jax.Array
    rho: jax.Array
    count: jax.Array
    it: jax.Array
    nge: jax.Array
    stalled: jax.Array
    short: jax.Array


def two_loop(g, S, Y, rho, count, m, hinv=None):
    """The L-BFGS direction ``-H g`` ``(n,)`` from the history ``S, Y (m, n)``, ``rho (m,)``
    with ``count`` pairs stored (slot ``count % m`` is the next), ``H_0 = hinv`` (default: the
    scaled identity of the newest pair).

    Only the ``min(count, m)`` stored pairs are visited: slots not yet filled since the last
    restart have ``rho = 0`` and would leave ``q`` and ``r`` unchanged, so the result is the
    recursion over all ``m`` slots bit for bit, at the cost of the stored pairs only (a round
    of ``auto-current`` restarts its history at every rebuild, and with 50 slots the empty
    ones cost as much as an evaluation each few iterations; docs/benchmarks.md, "Where an
    iteration's time goes")."""
    newest = (count - 1) % m
    order = (newest - jnp.arange(m)) % m  # newest to oldest
    stored = jnp.minimum(count, m)

    def first(k, c):
        q, alphas = c
        i = order[k]
        a = rho[i] * jnp.vdot(S[i], q)
        return q - a * Y[i], alphas.at[k].set(a)

    q, alphas = lax.fori_loop(0, stored, first, (g, jnp.zeros(m, g.dtype)))
    if hinv is None:
        sy = jnp.vdot(S[newest], Y[newest])
        yy = jnp.vdot(Y[newest], Y[newest])
        scale = jnp.where((count > 0) & (yy > 0), sy / jnp.where(yy > 0, yy, 1.0), 1.0)
        r = scale * q
    else:
        r = hinv(q)

    def second(j, r):
        k = stored - 1 - j  # oldest to newest
        i = order[k]
        b = rho[i] * jnp.vdot(Y[i], r)
        return r + S[i] * (alphas[k] - b)

    r = lax.fori_loop(0, stored, second, r)
    return -r


def lbfgs_minimize(
    grad_fn,
    x0,
    gtol,
    maxiter,
    memory: int = MEMORY,
    first_step: float = 1e-3,
    hinv=None,
    value_and_grad_fn=None,
    armijo_ftol: float = 0.0,
    crawl_limit: int = 0,
):
    """Minimise a function given its gradient ``grad_fn`` (pure, jit/vmap-safe).

    Args:
      grad_fn: ``x -> dJ/dx``, same shape as ``x0`` (1-D).
      x0: ``(n,)`` start.
      gtol: stop when ``max|g| <= gtol``.
      maxiter: cap on outer iterations.
      memory: number of stored curvature pairs.
      first_step: length (max-norm) of the first, steepest-descent trial step (without
        ``hinv``).
      hinv: optional preconditioner ``q -> H0^{-1} q``, a symmetric positive definite
        approximation of the inverse Hessian. It replaces the scaled identity of the two-loop
        recursion and gives the first step ``-H0^{-1} g`` (a Newton step for the reference
        operator).
      value_and_grad_fn: optional ``x -> (J, dJ/dx)``. With it every step must also decrease
        ``J`` (Armijo with the slack ``armijo_ftol``, far above rounding:
        :func:`~jaxcrack.linesearch.wolfe_line_search`), so the iteration is a descent method;
        it then replaces ``grad_fn``. Without it only the curvature test holds, and a step may
        climb over a barrier where ``J`` is not convex.
      armijo_ftol: the Armijo slack relative to ``1 + |J|`` (the solvers pass
        :attr:`~jaxcrack.options.RelaxOptions.armijo_ftol`).
      crawl_limit: static; if ``> 0``, also stop after this many consecutive steps shorter
        than :data:`CRAWL_STEP` times the quasi-Newton step (a failed search counts as a step
        of 0), so that the caller can rebuild ``hinv`` at the state reached (a preconditioner
        that has gone stale makes every step a tiny fraction of its direction).
    Returns:
      ``(x, RelaxInfo)``.
    """
    vg_fn = value_and_grad_fn
    s = lax.while_loop(
        lambda s: lbfgs_running(s, gtol, maxiter, crawl_limit),
        lambda s: lbfgs_iteration(
            s,
            grad_fn,
            vg_fn,
            memory=memory,
            first_step=first_step,
            hinv=hinv,
            armijo_ftol=armijo_ftol,
        ),
        lbfgs_init(grad_fn, x0, memory, vg_fn),
    )
    return s.x, lbfgs_info(s, gtol)


def lbfgs_init(grad_fn, x0, memory: int = MEMORY, value_and_grad_fn=None) -> LBFGSState:
    """The :class:`LBFGSState` at the start ``x0`` ``(n,)``: one gradient (and value)
    evaluation, an empty history."""
    n = x0.shape[0]
    if value_and_grad_fn is None:
        f0, g0 = jnp.zeros((), x0.dtype), grad_fn(x0)
    else:
        f0, g0 = value_and_grad_fn(x0)
    return LBFGSState(
        x=x0,
        f=f0,
        g=g0,
        S=jnp.zeros((memory, n), x0.dtype),
        Y=jnp.zeros((memory, n), x0.dtype),
        rho=jnp.zeros((memory,), x0.dtype),
        count=jnp.array(0),
        it=jnp.array(0),
        nge=jnp.array(1),
        stalled=jnp.array(False),
        short=jnp.array(0),
    )


def lbfgs_running(s: LBFGSState, gtol, maxiter, crawl_limit: int = 0):
    """Whether :func:`lbfgs_minimize` takes another iteration from ``s`` (bool scalar)."""
    gn = inf_norm(s.g)
    go = (gn > gtol) & jnp.isfinite(gn) & (s.it < maxiter) & ~s.stalled
    return go & (s.short < crawl_limit) if crawl_limit > 0 else go


def lbfgs_iteration(
    s: LBFGSState,
    grad_fn,
    value_and_grad_fn=None,
    *,
    memory: int = MEMORY,
    first_step: float = 1e-3,
    hinv=None,
    armijo_ftol: float = 0.0,
) -> LBFGSState:
    """One iteration of :func:`lbfgs_minimize` (direction, line search, history update):
    :func:`lbfgs_direction`, then :func:`lbfgs_update`."""
    d, fresh = lbfgs_direction(s, memory, first_step, hinv)
    return lbfgs_update(s, d, fresh, grad_fn, value_and_grad_fn, memory=memory,
                        armijo_ftol=armijo_ftol)  # fmt: skip


def not_descent(g, d):
    """Whether ``d`` fails to be a descent direction at gradient ``g`` (``g . d`` not
    negative, or not finite)."""
    dphi0 = jnp.vdot(g, d)
    return ~(dphi0 < 0) | ~jnp.isfinite(dphi0)


def lbfgs_direction(
    s: LBFGSState, memory: int = MEMORY, first_step: float = 1e-3, hinv=None, fallback=True
):
    """The search direction from ``s`` and whether it is a fresh (steepest-descent) one:
    ``(d (n,), fresh)``. Where the quasi-Newton direction does not descend
    (:func:`not_descent`) it is replaced by steepest descent; with ``hinv`` that costs a
    preconditioner solve, which ``lax.cond`` skips otherwise. ``fallback=False`` leaves that
    replacement (with ``hinv``) to the caller: a caller that vmaps this function decides it
    once for its whole batch, since a vmapped ``lax.cond`` would pay the solve on every lane."""
    # With no stored pairs the two-loop recursion already returns the preconditioned
    # steepest-descent direction; it is recomputed only if the quasi-Newton direction is not
    # a descent direction (rare).
    d = two_loop(s.g, s.S, s.Y, s.rho, s.count, memory, hinv)
    gn = inf_norm(s.g)

    def steepest(g):
        if hinv is None:
            return -g * (first_step / jnp.where(gn > 0, gn, 1.0))
        return -hinv(g)

    bad = not_descent(s.g, d)
    fresh = (s.count == 0) | bad
    if hinv is None:
        d = jnp.where(fresh, steepest(s.g), d)
    elif fallback:
        d = lax.cond(bad, steepest, lambda g: d, s.g)
    return d, fresh


def lbfgs_update(
    s: LBFGSState,
    d,
    fresh,
    grad_fn,
    value_and_grad_fn=None,
    *,
    memory: int = MEMORY,
    armijo_ftol: float = 0.0,
) -> LBFGSState:
    """The line search along ``d`` from ``s`` and the history update."""
    dphi0 = jnp.vdot(s.g, d)
    search = wolfe_line_search(
        value_and_grad_fn, grad_fn, s.x, d, dphi0, jnp.ones((), s.x.dtype), s.f, ftol=armijo_ftol
    )
    return lbfgs_accept(s, d, fresh, search, memory=memory)


def lbfgs_accept(s: LBFGSState, d, fresh, search, *, memory: int = MEMORY, active=True):
    """The iterate after the line search along ``d``: ``search`` is its
    ``(a, J, g, evaluations, success)`` (:func:`~jaxcrack.linesearch.wolfe_result`); the
    step is taken where it moved, and the curvature pair stored where it is a good one.
    Where ``active`` is false the iterate is returned as it is."""
    a, f_new, g_new, nev, ok = search
    # ``active is True`` (a plain single-lane iteration) traces exactly the unmasked update.
    if active is True:
        mask = lambda x: x  # noqa: E731
        keep = lambda new, old: new  # noqa: E731
    else:
        mask = lambda x: active & x  # noqa: E731
        keep = lambda new, old: jnp.where(active, new, old)  # noqa: E731
    step = a * d
    y = g_new - s.g
    sy = jnp.vdot(step, y)
    good = mask(ok & (sy > 1e-14 * jnp.sqrt(jnp.vdot(step, step) * jnp.vdot(y, y))))
    slot = s.count % memory
    # Only one history row changes; a pair with rho = 0 is ignored by the recursion, so a
    # reset clears rho and the counter instead of copying the whole (m, n) history.
    S = s.S.at[slot].set(jnp.where(good, step, s.S[slot]))
    Y = s.Y.at[slot].set(jnp.where(good, y, s.Y[slot]))
    rho = s.rho.at[slot].set(jnp.where(good, 1.0 / jnp.where(sy != 0, sy, 1.0), s.rho[slot]))
    moved = mask(a > 0)
    # A failed search from a fresh (steepest-descent) start cannot make progress: stop and
    # report non-convergence rather than spin until maxiter.
    reset = mask(~ok)
    count = jnp.where(good, s.count + 1, jnp.where(reset, 0, s.count))
    rho = jnp.where(reset, jnp.zeros_like(rho), rho)
    return LBFGSState(
        x=jnp.where(moved, s.x + step, s.x),
        f=jnp.where(moved, f_new, s.f),
        g=jnp.where(moved, g_new, s.g),
        S=S,
        Y=Y,
        rho=rho,
        count=count,
        it=keep(s.it + 1, s.it),
        nge=keep(s.nge + nev, s.nge),
        stalled=keep(~moved & fresh, s.stalled),
        short=keep(jnp.where(a < CRAWL_STEP, s.short + 1, 0), s.short),
    )


def lbfgs_info(s: LBFGSState, gtol):
    """The :class:`~jaxcrack.contract.RelaxInfo` of the iterate ``s``."""
    return relax_info(s.it, s.nge, inf_norm(s.g), s.x, gtol)
