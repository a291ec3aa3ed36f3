"""Mechanical relaxation (P1): minimise J~ over the free vertex displacements at fixed phi, p.

Solvers behind one interface (:func:`relax`), all running under ``jax.jit`` and ``jax.vmap``:

- ``"plbfgs"`` (and ``"auto"``, the default): L-BFGS whose initial inverse Hessian is the
  exact inverse of the all-wet uniaxial-state Hessian at the current ``p``
  (:mod:`jaxcrack.precond`: FFT in y, block-tridiagonal solve in x, ``O(N log N)``).
- ``"plbfgs-strip"``: the same with the operator homogenised over each strip from the per-cell
  Hessians of the warm start, so it follows a growing dry region (costlier to build).
- ``"lbfgs"``: unpreconditioned L-BFGS. All three use a strong-Wolfe line search driven by
  directional derivatives (curvature test ``|phi'(a)| <= c2 |phi'(0)|``, bracketing by the sign
  of ``phi'`` with safeguarded secant steps) plus an Armijo decrease test with a slack of
  ``1e-11 (1 + |J~|)``, far above the rounding of ``J~``. DESIGN.md section 3 shows that plain
  function-value line searches stall near ``max|grad| ~ 1e-7`` because ``J~`` changes below its
  rounding there; the slack makes the decrease test pass there, derivatives keep their
  precision, so these solvers converge to ``1e-12``. Without the decrease test, steps climbed
  over barriers in the shear-band regime (S3, docs/benchmarks.md).
- ``"jaxopt-lbfgs"`` and ``"jaxopt-ncg"``: jaxopt's LBFGS and NonlinearCG (jaxopt is archived;
  it is imported lazily). Their stopping test is on the l2 norm of the gradient, which is stricter
  than ours.
- ``"optax-lbfgs"``: ``optax.lbfgs`` with its zoom line search inside a ``lax.while_loop``.

Every solver stops on the same criterion, ``max_n |dJ~/du_n| <= gtol`` (an absolute force per
vertex, in units of ``v_w p_gamma`` per cell edge), and reports :class:`RelaxInfo`. The default
``gtol`` is justified by the convergence study in ``scripts/convergence_study.py`` (see
docs/convergence.md).
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from . import precond
from ._checks import require_x64
from .energy import free_to_full, full_to_free, mechanical_energy
from .lattice import TriangularLattice
from .newton import element_hessians, projected_newton, trust_region_newton
from .params import Params

__all__ = [
    "RelaxInfo",
    "relax",
    "relax_free",
    "SOLVERS",
    "DEFAULT_GTOL",
    "DEFAULT_MAXITER",
    "lbfgs_minimize",
]

SOLVERS = (
    "auto",
    "plbfgs",
    "newton",
    "newton-tr",
    "plbfgs-strip",
    "plbfgs-restart",
    "lbfgs",
    "jaxopt-lbfgs",
    "jaxopt-ncg",
    "optax-lbfgs",
)
DEFAULT_GTOL = 1e-9
DEFAULT_MAXITER = 20000
_MEMORY = 10


class RelaxInfo(NamedTuple):
    """Diagnostics of one relaxation (scalars; batched under vmap).

    iterations: outer iterations; grad_evals: gradient evaluations (line search included);
    grad_norm: final ``max_n |dJ~/du_n|``; converged: ``grad_norm <= gtol`` and finite.
    """

    iterations: jax.Array
    grad_evals: jax.Array
    grad_norm: jax.Array
    converged: jax.Array


def _inf_norm(g):
    return jnp.max(jnp.abs(g))


# --------------------------------------------------------------------------------------------
# L-BFGS with a derivative-only line search
# --------------------------------------------------------------------------------------------


class _LSState(NamedTuple):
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


# Sufficient-decrease constants of the line search: Armijo's c1, and the slack ``ftol`` (relative
# to ``1 + |J|``) that keeps the test blind to rounding. ``J~`` is a sum of ``M`` terms whose
# rounding error is about 1e-14 at 40x40 (scripts/s3_diagnosis.py measures it); 1e-11 is a
# thousand times that, so near a minimum, where a step changes ``J~`` by less than its rounding,
# the test always passes and the derivative-only convergence of DESIGN.md section 3 is kept.
_ARMIJO_C1 = 1e-4
_ARMIJO_FTOL = 1e-11


def _line_search(grad_fn, x, d, dphi0, a0, c2=0.9, max_evals=30):
    """Find ``a`` with ``|phi'(a)| <= c2 |phi'(0)|`` for ``phi(a) = J(x + a d)`` from ``phi'``.

    Returns ``(a, g(x + a d), evaluations, success)``. On failure it returns the largest step
    known to lie on the descending side (``a_lo``; 0 if none), so a failed search never
    climbs. Without function values nothing stops the accepted point from lying past a barrier
    (higher than ``x``); :func:`_line_search_armijo` adds that test.
    """
    a, _, g, n, ok = _line_search_armijo(None, grad_fn, x, d, dphi0, a0, None, c2, max_evals)
    return a, g, n, ok


def _line_search_armijo(vg_fn, grad_fn, x, d, dphi0, a0, f0, c2=0.9, max_evals=30):
    """The strong-Wolfe search of :func:`_line_search`, with (given ``vg_fn: x -> (J, g)`` and
    ``f0 = J(x)``) the sufficient-decrease test

        ``phi(a) <= phi(0) + c1 a phi'(0) + ftol (1 + |phi(0)|)``.

    A point that fails it is an overshoot, whatever the sign of ``phi'`` there: the bracket
    shrinks towards the last point that passed both tests, by quadratic interpolation of
    ``phi``. In the shear-band regime (S3,
    docs/benchmarks.md) the curvature test alone accepted steps that raised ``J~`` by up to
    0.4 across a barrier between basins, and L-BFGS then wandered for 20000 iterations with
    ``max|grad|`` growing to 30-40. ``vg_fn = None`` gives the derivative-only search.

    Returns ``(a, J(x + a d) (f0 or 0 without vg_fn), g(x + a d), evaluations, success)``.
    """
    inf = jnp.array(jnp.inf, dtype=x.dtype)
    zero = jnp.zeros((), x.dtype)
    f0 = zero if f0 is None else f0
    slack = _ARMIJO_FTOL * (1.0 + jnp.abs(f0))
    init = _LSState(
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

    def cond(s):
        return (~s.done) & (s.n < max_evals)

    def body(s):
        if vg_fn is None:
            g = grad_fn(x + s.a * d)
            f = zero
            armijo = jnp.array(True)
        else:
            f, g = vg_fn(x + s.a * d)
            armijo = f <= f0 + _ARMIJO_C1 * s.a * dphi0 + slack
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
        return _LSState(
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

    s = lax.while_loop(cond, body, init)
    a = jnp.where(s.done, s.a_acc, s.a_lo)
    f = jnp.where(s.done, s.f_acc, s.f_lo)
    g = jnp.where(s.done, s.g_acc, s.g_lo)
    return a, f, g, s.n, s.done


class _LBFGSState(NamedTuple):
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


def _two_loop(g, S, Y, rho, count, m, hinv=None):
    newest = (count - 1) % m
    order = (newest - jnp.arange(m)) % m  # newest to oldest

    def first(q, i):
        a = rho[i] * jnp.vdot(S[i], q)
        return q - a * Y[i], a

    q, alphas = lax.scan(first, g, order)
    if hinv is None:
        sy = jnp.vdot(S[newest], Y[newest])
        yy = jnp.vdot(Y[newest], Y[newest])
        scale = jnp.where((count > 0) & (yy > 0), sy / jnp.where(yy > 0, yy, 1.0), 1.0)
        r = scale * q
    else:
        r = hinv(q)

    def second(r, ia):
        i, a = ia
        b = rho[i] * jnp.vdot(Y[i], r)
        return r + S[i] * (a - b), None

    r, _ = lax.scan(second, r, (order[::-1], alphas[::-1]))
    return -r


def lbfgs_minimize(
    grad_fn,
    x0,
    gtol,
    maxiter,
    memory: int = _MEMORY,
    first_step: float = 1e-3,
    hinv=None,
    value_and_grad_fn=None,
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
        ``J`` (Armijo, with a slack far above rounding: :func:`_line_search_armijo`), so the
        iteration is a descent method; it then replaces ``grad_fn``. Without it only the
        curvature test holds, and a step may climb over a barrier where ``J`` is not convex.
    Returns:
      ``(x, RelaxInfo)``.
    """
    n = x0.shape[0]
    vg_fn = value_and_grad_fn
    if vg_fn is None:
        f0, g0 = jnp.zeros((), x0.dtype), grad_fn(x0)
    else:
        f0, g0 = vg_fn(x0)
    init = _LBFGSState(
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
    )

    def cond(s):
        gn = _inf_norm(s.g)
        return (gn > gtol) & jnp.isfinite(gn) & (s.it < maxiter) & ~s.stalled

    def body(s):
        # With no stored pairs the two-loop recursion already returns the preconditioned
        # steepest-descent direction; it is recomputed only if the quasi-Newton direction is not
        # a descent direction (rare; lax.cond skips the extra preconditioner solve otherwise).
        d = _two_loop(s.g, s.S, s.Y, s.rho, s.count, memory, hinv)
        dphi0 = jnp.vdot(s.g, d)
        gn = _inf_norm(s.g)

        def steepest(g):
            if hinv is None:
                return -g * (first_step / jnp.where(gn > 0, gn, 1.0))
            return -hinv(g)

        fresh = (s.count == 0) | ~(dphi0 < 0) | ~jnp.isfinite(dphi0)
        if hinv is None:
            d = jnp.where(fresh, steepest(s.g), d)
        else:
            d = lax.cond(~(dphi0 < 0) | ~jnp.isfinite(dphi0), steepest, lambda g: d, s.g)
        dphi0 = jnp.vdot(s.g, d)
        a, f_new, g_new, nev, ok = _line_search_armijo(
            vg_fn, grad_fn, s.x, d, dphi0, jnp.ones((), s.x.dtype), s.f
        )
        step = a * d
        y = g_new - s.g
        sy = jnp.vdot(step, y)
        good = ok & (sy > 1e-14 * jnp.sqrt(jnp.vdot(step, step) * jnp.vdot(y, y)))
        slot = s.count % memory
        # Only one history row changes; a pair with rho = 0 is ignored by the recursion, so a
        # reset clears rho and the counter instead of copying the whole (m, n) history.
        S = s.S.at[slot].set(jnp.where(good, step, s.S[slot]))
        Y = s.Y.at[slot].set(jnp.where(good, y, s.Y[slot]))
        rho = s.rho.at[slot].set(jnp.where(good, 1.0 / jnp.where(sy != 0, sy, 1.0), s.rho[slot]))
        moved = a > 0
        # A failed search from a fresh (steepest-descent) start cannot make progress: stop and
        # report non-convergence rather than spin until maxiter.
        reset = ~ok
        count = jnp.where(good, s.count + 1, jnp.where(reset, 0, s.count))
        rho = jnp.where(reset, jnp.zeros_like(rho), rho)
        return _LBFGSState(
            x=jnp.where(moved, s.x + step, s.x),
            f=jnp.where(moved, f_new, s.f),
            g=jnp.where(moved, g_new, s.g),
            S=S,
            Y=Y,
            rho=rho,
            count=count,
            it=s.it + 1,
            nge=s.nge + nev,
            stalled=~moved & fresh,
        )

    s = lax.while_loop(cond, body, init)
    gn = _inf_norm(s.g)
    info = RelaxInfo(s.it, s.nge, gn, (gn <= gtol) & jnp.all(jnp.isfinite(s.x)))
    return s.x, info


# --------------------------------------------------------------------------------------------
# Library solvers
# --------------------------------------------------------------------------------------------


def _import_jaxopt():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt
    return jaxopt


def _jaxopt_minimize(kind, fun, grad_fn, x0, gtol, maxiter):
    jaxopt = _import_jaxopt()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        if kind == "jaxopt-lbfgs":
            solver = jaxopt.LBFGS(fun=fun, maxiter=maxiter, tol=gtol, history_size=_MEMORY)
        else:
            solver = jaxopt.NonlinearCG(fun=fun, maxiter=maxiter, tol=gtol)
        x, state = solver.run(x0)
    gn = _inf_norm(grad_fn(x))
    info = RelaxInfo(
        jnp.asarray(state.iter_num),
        jnp.asarray(state.num_grad_eval) + 1,
        gn,
        (gn <= gtol) & jnp.all(jnp.isfinite(x)),
    )
    return x, info


def _optax_minimize(fun, grad_fn, x0, gtol, maxiter):
    import optax

    opt = optax.lbfgs(memory_size=_MEMORY)
    vg = optax.value_and_grad_from_state(fun)

    def cond(c):
        x, state, it, nge, gn = c
        return (gn > gtol) & jnp.isfinite(gn) & (it < maxiter)

    def body(c):
        x, state, it, nge, _ = c
        value, grad = vg(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=fun)
        x = optax.apply_updates(x, updates)
        steps = optax.tree.get(state, "num_linesearch_steps")
        g_next = optax.tree.get(state, "grad")
        return x, state, it + 1, nge + steps, _inf_norm(g_next)

    state = opt.init(x0)
    carry = (x0, state, jnp.array(0), jnp.array(1), _inf_norm(grad_fn(x0)))
    x, state, it, nge, _ = lax.while_loop(cond, body, carry)
    gn = _inf_norm(grad_fn(x))
    return x, RelaxInfo(it, nge, gn, (gn <= gtol) & jnp.all(jnp.isfinite(x)))


# --------------------------------------------------------------------------------------------
# Interface
# --------------------------------------------------------------------------------------------


def _preconditioner(lattice, p, params, x=None):
    """``q -> P^{-1} q`` for the uniform-state operator at ``p``, or (given the state ``x``)
    the strip-homogenised operator of its per-cell Hessians."""
    H = precond.uniform_gradient_hessian(lattice, p, params)
    if x is not None:
        Hc = precond.cell_gradient_hessians(lattice, free_to_full(lattice, x), params)
        H = precond.strip_average(lattice, Hc, H)
    factor = precond.factorize(lattice, H)
    return lambda q: precond.apply_inverse(lattice, factor, q)


def _restarted_plbfgs(lattice, grad_fn, x0, p, params, gtol, maxiter, chunk=300, vg_fn=None):
    """Strip-homogenised preconditioned L-BFGS, rebuilt from the current state every ``chunk``
    iterations (the memory is dropped at each rebuild)."""

    def cond(c):
        x, it, nge, gn, k = c
        return (gn > gtol) & jnp.isfinite(gn) & (it < maxiter)

    def body(c):
        x, it, nge, gn, k = c
        x, info = lbfgs_minimize(
            grad_fn,
            x,
            gtol,
            jnp.minimum(chunk, maxiter - it),
            hinv=_preconditioner(lattice, p, params, x),
            value_and_grad_fn=vg_fn,
        )
        return x, it + info.iterations, nge + info.grad_evals, info.grad_norm, k + 1

    g0 = grad_fn(x0)
    c = (x0, jnp.array(0), jnp.array(1), _inf_norm(g0), jnp.array(0))
    x, it, nge, gn, _ = lax.while_loop(cond, body, c)
    return x, RelaxInfo(it, nge, gn, (gn <= gtol) & jnp.all(jnp.isfinite(x)))


AUTO_SWITCH = 1000
# Read when relax_free is traced. False restores the derivative-only line search of the
# L-BFGS solvers (before the S3 diagnosis); scripts/s3_diagnosis.py compares the two.
_DESCENT_LINE_SEARCH = True


def _hess_blocks(lattice, params):
    def blocks(x):
        H_D = precond.cell_gradient_hessians(lattice, free_to_full(lattice, x), params)
        return element_hessians(lattice, H_D)

    return blocks


def _auto(lattice, grad_fn, x0, p, params, gtol, maxiter, vg_fn=None):
    """The default, descent first and Newton near the minimum (DESIGN.md section 3):

    1. L-BFGS preconditioned by the uniform-state operator, up to ``AUTO_SWITCH`` iterations
       (this alone converges every event of the crack-like and IP-like regimes measured);
    2. if not converged (the shear-band regime), projected Newton with sparse direct solves
       from the descended state, up to 50 iterations;
    3. if Newton stalls, the L-BFGS of step 1 again from Newton's state, for the rest of the
       ``maxiter`` budget.

    Measured on the first S3 event at 40x40 (K = G = 1e3, docs/benchmarks.md): the minimum has
    about 150 wet shear-band cells with ``b tr U`` between 0.9 and 1, within ``1e-6`` in tr U of
    the edge of the C1 band of g, where the curvature of ``f~_e`` in tr U jumps from about
    ``5e5`` to 0. Newton's quadratic model holds only inside that sliver, so step 2 (and
    newton-tr) stalls there; at 24x24 step 2 converges after step 1. Step 3 was
    strip-preconditioned restarts, which drop the L-BFGS memory every 300 iterations; on that
    event they ended at max|grad| 8.4e-9 after 21009 iterations, the continuation converged
    after 15924.
    """
    x, info = lbfgs_minimize(
        grad_fn,
        x0,
        gtol,
        min(AUTO_SWITCH, maxiter),
        hinv=_preconditioner(lattice, p, params),
        value_and_grad_fn=vg_fn,
    )

    def newton_then_restart(x):
        x, it, nge, gn = projected_newton(
            grad_fn, _hess_blocks(lattice, params), lattice, x, gtol, 50
        )

        def restart(x):
            x2, i2 = lbfgs_minimize(
                grad_fn,
                x,
                gtol,
                jnp.maximum(maxiter - AUTO_SWITCH - it, 1),
                hinv=_preconditioner(lattice, p, params),
                value_and_grad_fn=vg_fn,
            )
            # Where no phase converges within the budget, return the state with the smaller
            # gradient (every phase descends, so either has a lower J~ than the warm start).
            better = i2.grad_norm < gn
            return jnp.where(better, x2, x), RelaxInfo(
                it + i2.iterations,
                nge + i2.grad_evals,
                jnp.minimum(i2.grad_norm, gn),
                i2.converged,
            )

        done = RelaxInfo(it, nge, gn, (gn <= gtol) & jnp.all(jnp.isfinite(x)))
        return lax.cond(done.converged, lambda x: (x, done), restart, x)

    def more(x):
        x2, i2 = newton_then_restart(x)
        better = i2.grad_norm < info.grad_norm
        x = jnp.where(better, x2, x)
        i2 = i2._replace(grad_norm=jnp.minimum(i2.grad_norm, info.grad_norm))
        return x, RelaxInfo(
            info.iterations + i2.iterations,
            info.grad_evals + i2.grad_evals,
            i2.grad_norm,
            i2.converged,
        )

    return lax.cond(info.converged | (maxiter <= AUTO_SWITCH), lambda x: (x, info), more, x)


def relax_free(lattice, x0, phi, p, params, solver="auto", gtol=DEFAULT_GTOL, maxiter=None):
    """Pure relaxation on the free-vertex vector ``x`` ``(2 N_free,)``; returns ``(x, info)``.

    This is the traced building block used inside jitted steps; :func:`relax` is the validated
    public wrapper. ``solver``, ``gtol`` and ``maxiter`` must be static Python values.
    """
    if maxiter is None:
        maxiter = DEFAULT_MAXITER
    phi = jnp.asarray(phi, dtype=jnp.float64)

    def fun(x):
        return mechanical_energy(lattice, free_to_full(lattice, x), phi, p, params)

    grad_fn = jax.grad(fun)
    # The in-house L-BFGS solvers also test the energy decrease (Armijo, with a slack above
    # rounding), so they are descent methods; see _line_search_armijo and the S3 section of
    # docs/benchmarks.md.
    vg_fn = jax.value_and_grad(fun) if _DESCENT_LINE_SEARCH else None
    if solver == "lbfgs":
        return lbfgs_minimize(grad_fn, x0, gtol, maxiter, value_and_grad_fn=vg_fn)
    if solver == "newton":
        x, it, nge, gn = projected_newton(
            grad_fn, _hess_blocks(lattice, params), lattice, x0, gtol, maxiter
        )
        return x, RelaxInfo(it, nge, gn, (gn <= gtol) & jnp.all(jnp.isfinite(x)))
    if solver == "newton-tr":
        x, it, nge, gn = trust_region_newton(
            grad_fn, x0, gtol, maxiter, _preconditioner(lattice, p, params)
        )
        return x, RelaxInfo(it, nge, gn, (gn <= gtol) & jnp.all(jnp.isfinite(x)))
    if solver == "plbfgs-restart":
        return _restarted_plbfgs(lattice, grad_fn, x0, p, params, gtol, maxiter, vg_fn=vg_fn)
    if solver == "auto":
        return _auto(lattice, grad_fn, x0, p, params, gtol, maxiter, vg_fn=vg_fn)
    if solver in ("plbfgs", "plbfgs-strip"):
        x_strip = x0 if solver == "plbfgs-strip" else None
        return lbfgs_minimize(
            grad_fn,
            x0,
            gtol,
            maxiter,
            hinv=_preconditioner(lattice, p, params, x_strip),
            value_and_grad_fn=vg_fn,
        )
    if solver in ("jaxopt-lbfgs", "jaxopt-ncg"):
        return _jaxopt_minimize(solver, fun, grad_fn, x0, gtol, maxiter)
    if solver == "optax-lbfgs":
        return _optax_minimize(fun, grad_fn, x0, gtol, maxiter)
    raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")


@functools.partial(jax.jit, static_argnames=("lattice", "solver", "gtol", "maxiter"))
def _relax_jit(lattice, u0, phi, p, params, solver, gtol, maxiter):
    x, info = relax_free(lattice, full_to_free(lattice, u0), phi, p, params, solver, gtol, maxiter)
    return free_to_full(lattice, x), info


def check_solver_options(solver, gtol, maxiter):
    """Validate the static relaxation options (raises ``ValueError`` naming the parameter)."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if not (isinstance(gtol, (int, float)) and gtol > 0):
        raise ValueError(f"gtol must be a float > 0, got {gtol!r}")
    if maxiter is not None and (
        isinstance(maxiter, bool) or not isinstance(maxiter, int) or maxiter < 1
    ):
        raise ValueError(f"maxiter must be an integer >= 1, got {maxiter!r}")


def relax(
    lattice: TriangularLattice,
    u0,
    phi,
    p,
    params: Params,
    *,
    solver: str = "auto",
    gtol: float = DEFAULT_GTOL,
    maxiter: int | None = None,
):
    """Relax the vertex displacements at fixed ``phi`` and ``p`` (procedure P1 of the paper).

    Args:
      lattice: :class:`TriangularLattice`.
      u0: ``(N, 2)`` warm start (bottom-row entries are ignored and returned as 0).
      phi: ``(M,)`` 0 wet / 1 dry.
      p: scalar pressure ``p~``.
      params: :class:`Params`.
      solver: one of :data:`SOLVERS`; ``"auto"`` picks the fastest accurate solver.
      gtol: stop when ``max_n |dJ~/du_n| <= gtol``.
      maxiter: iteration cap (default 20000).
    Returns:
      ``(u, info)``: relaxed ``(N, 2)`` displacements and :class:`RelaxInfo`.

    Jit- and vmap-compatible; the function itself is jitted with the lattice and options static.
    Differentiable in ``p``, ``params.K`` and ``params.G`` through the implicit function theorem
    (:func:`jaxcrack.sensitivity.implicit_displacements`); ``u0`` and ``phi`` get no derivative.
    """
    require_x64()
    check_solver_options(solver, gtol, maxiter)
    u0 = jnp.asarray(u0, dtype=jnp.float64)
    if u0.shape[-2:] != (lattice.num_vertices, 2):
        raise ValueError(f"u0 must have shape ({lattice.num_vertices}, 2), got {u0.shape}")
    phi = jnp.asarray(phi, dtype=jnp.float64)
    if phi.shape[-1:] != (lattice.num_cells,):
        raise ValueError(f"phi must have shape ({lattice.num_cells},), got {phi.shape}")
    # The solver loop is not differentiated; derivatives with respect to p, K and G come from
    # the implicit function theorem at the minimum (jaxcrack.sensitivity), so jax.grad and
    # jax.jacfwd of functions of the relaxed state work.
    sg = lax.stop_gradient
    u, info = _relax_jit(lattice, sg(u0), sg(phi), sg(p), sg(params), solver, float(gtol), maxiter)
    from .sensitivity import implicit_displacements  # local: sensitivity imports this module

    return implicit_displacements(lattice, u, phi, p, params), info
