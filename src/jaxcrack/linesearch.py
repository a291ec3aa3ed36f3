"""Line searches driven by directional derivatives, with an optional Armijo test.

DESIGN.md section 3: line searches that compare function values stall near
``max|grad| ~ 1e-7``, where ``J~`` changes by less than its rounding. These searches bracket by
the sign of ``phi'(a)`` and accept on the curvature test ``|phi'(a)| <= c2 |phi'(0)|``; the
Armijo decrease test, when asked for, carries a slack far above rounding, so it never blocks
convergence to ``1e-12`` while still refusing steps over a barrier of the non-convex energy.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

__all__ = [
    "ARMIJO_C1",
    "LineSearchState",
    "derivative_line_search",
    "wolfe_line_search",
    "wolfe_init",
    "wolfe_running",
    "wolfe_evaluate",
    "wolfe_result",
]


class LineSearchState(NamedTuple):
    a: jax.Array
    a_lo: jax.Array
    d_lo: jax.Array
    g_lo: jax.Array
    f_lo: jax.Array
    a_hi: jax.Array
    d_hi: jax.Array
    g_acc: jax.Array
    f_acc: jax.Array
    a_acc: jax.Array
    done: jax.Array
    n: jax.Array


# Armijo's c1. The slack ``ftol`` (RelaxOptions.armijo_ftol, relative to ``1 + |J|``) keeps the
# sufficient-decrease test blind to rounding. ``J~`` is a sum of ``M`` terms whose
# rounding error is about 1e-14 at 40x40 (scripts/s3_diagnosis.py measures it); 1e-11 is a
# thousand times that, so near a minimum, where a step changes ``J~`` by less than its rounding,
# the test always passes and the derivative-only convergence of DESIGN.md section 3 is kept.
ARMIJO_C1 = 1e-4


def derivative_line_search(grad_fn, x, d, dphi0, a0, c2=0.9, max_evals=30):
    """Find ``a`` with ``|phi'(a)| <= c2 |phi'(0)|`` for ``phi(a) = J(x + a d)`` from ``phi'``.

    Returns ``(a, g(x + a d), evaluations, success)``. On failure it returns the largest step
    known to lie on the descending side (``a_lo``; 0 if none), so a failed search never
    climbs. Without function values nothing stops the accepted point from lying past a barrier
    (higher than ``x``); :func:`wolfe_line_search` adds that test.
    """
    a, _, g, n, ok = wolfe_line_search(None, grad_fn, x, d, dphi0, a0, None, c2, max_evals)
    return a, g, n, ok


def wolfe_line_search(vg_fn, grad_fn, x, d, dphi0, a0, f0, c2=0.9, max_evals=30, ftol=0.0):
    """The strong-Wolfe search of :func:`derivative_line_search`, with (given
    ``vg_fn: x -> (J, g)`` and ``f0 = J(x)``) the sufficient-decrease test

        ``phi(a) <= phi(0) + c1 a phi'(0) + ftol (1 + |phi(0)|)``.

    A point that fails it is an overshoot, whatever the sign of ``phi'`` there: the bracket
    shrinks towards the last point that passed both tests, by quadratic interpolation of
    ``phi``. In the shear-band regime (S3,
    docs/benchmarks.md) the curvature test alone accepted steps that raised ``J~`` by up to
    0.4 across a barrier between basins, and L-BFGS then wandered for 20000 iterations with
    ``max|grad|`` growing to 30-40. ``vg_fn = None`` gives the derivative-only search.

    Returns ``(a, J(x + a d) (f0 or 0 without vg_fn), g(x + a d), evaluations, success)``.
    """
    init = wolfe_init(x, dphi0, a0, f0)
    s = lax.while_loop(
        lambda s: wolfe_running(s, max_evals),
        lambda s: wolfe_evaluate(s, vg_fn, grad_fn, x, d, dphi0, f0, c2, ftol),
        init,
    )
    return wolfe_result(s)


def wolfe_init(x, dphi0, a0, f0) -> LineSearchState:
    """The state of :func:`wolfe_line_search` before its first evaluation (``f0`` ``None``
    without function values)."""
    inf = jnp.array(jnp.inf, dtype=x.dtype)
    zero = jnp.zeros((), x.dtype)
    f0 = zero if f0 is None else f0
    return LineSearchState(
        a=a0,
        a_lo=zero,
        d_lo=dphi0,
        g_lo=jnp.zeros_like(x),
        f_lo=f0,
        a_hi=inf,
        d_hi=zero,
        g_acc=jnp.zeros_like(x),
        f_acc=f0,
        a_acc=zero,
        done=jnp.array(False),
        n=jnp.array(0),
    )


def wolfe_running(s: LineSearchState, max_evals=30):
    """Whether the search takes another evaluation."""
    return (~s.done) & (s.n < max_evals)


def wolfe_evaluate(s: LineSearchState, vg_fn, grad_fn, x, d, dphi0, f0, c2=0.9, ftol=0.0):
    """One evaluation of :func:`wolfe_line_search` at ``x + s.a d`` and the next trial step."""
    zero = jnp.zeros((), x.dtype)
    f0 = zero if f0 is None else f0
    slack = ftol * (1.0 + jnp.abs(f0))
    if vg_fn is None:
        g = grad_fn(x + s.a * d)
        f = zero
        armijo = jnp.array(True)
    else:
        f, g = vg_fn(x + s.a * d)
        armijo = f <= f0 + ARMIJO_C1 * s.a * dphi0 + slack
    dphi = jnp.vdot(g, d)
    ok = armijo & (jnp.abs(dphi) <= c2 * jnp.abs(dphi0))
    descending = armijo & (dphi < 0)
    a_lo = jnp.where(~ok & descending, s.a, s.a_lo)
    d_lo = jnp.where(~ok & descending, dphi, s.d_lo)
    g_lo = jnp.where(~ok & descending, g, s.g_lo)
    f_lo = jnp.where(~ok & descending, f, s.f_lo)
    a_hi = jnp.where(~ok & ~descending, s.a, s.a_hi)
    # Past a barrier phi' can be negative again; the secant then needs a positive slope at
    # a_hi, and |phi'(0)| stands in for it (as for a non-finite gradient below).
    d_hi = jnp.where(~ok & ~descending, jnp.where(armijo, dphi, jnp.abs(dphi0)), s.d_hi)
    bracketed = jnp.isfinite(a_hi)
    width = a_hi - a_lo
    secant = a_lo - d_lo * width / jnp.where(d_hi != d_lo, d_hi - d_lo, 1.0)
    secant = jnp.clip(secant, a_lo + 0.1 * width, a_hi - 0.1 * width)
    # After an Armijo failure, the minimiser of the quadratic through (a_lo, phi, phi') and
    # (a, phi), kept in [1%, 50%] of the way from a_lo: a rise of J~ by far more than the
    # predicted decrease cuts the step by up to 100x at once, where the secant on the
    # stand-in slope only halves it. On the first S3 event at 24x24 this cut plbfgs from
    # 31414 to 11005 evaluations (13134 without the Armijo test).
    h = s.a - s.a_lo
    curv = f - s.f_lo - s.d_lo * h
    quad = s.a_lo - s.d_lo * h**2 / (2.0 * jnp.where(curv > 0, curv, 1.0))
    quad = jnp.where(curv > 0, quad, s.a_lo + 0.5 * h)
    quad = jnp.clip(quad, s.a_lo + 0.01 * h, s.a_lo + 0.5 * h)
    nxt = jnp.where(bracketed, jnp.where(armijo, secant, quad), 4.0 * s.a)
    # A non-finite gradient is treated as an overshoot: shrink towards a_lo.
    finite = jnp.isfinite(dphi) & jnp.isfinite(f)
    a_hi = jnp.where(finite, a_hi, s.a)
    d_hi = jnp.where(finite, d_hi, jnp.abs(dphi0))
    nxt = jnp.where(finite, nxt, 0.5 * (a_lo + s.a))
    ok = ok & finite
    return LineSearchState(
        a=nxt,
        a_lo=a_lo,
        d_lo=d_lo,
        g_lo=g_lo,
        f_lo=f_lo,
        a_hi=a_hi,
        d_hi=d_hi,
        g_acc=jnp.where(ok, g, s.g_acc),
        f_acc=jnp.where(ok, f, s.f_acc),
        a_acc=jnp.where(ok, s.a, s.a_acc),
        done=ok,
        n=s.n + 1,
    )


def wolfe_result(s: LineSearchState):
    """``(a, J, g, evaluations, success)`` of a finished search: the accepted point, or (where
    it failed) the largest step known to lie on the descending side."""
    a = jnp.where(s.done, s.a_acc, s.a_lo)
    f = jnp.where(s.done, s.f_acc, s.f_lo)
    g = jnp.where(s.done, s.g_acc, s.g_lo)
    return a, f, g, s.n, s.done
