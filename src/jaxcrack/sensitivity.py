"""Exact derivatives of relaxed states and event pressures with respect to K, G, p and gamma.

A run of the model is a discrete sequence of flips; as a function of ``K`` and ``G`` it is
piecewise constant, so its derivative is zero almost everywhere and undefined at the switches.
This module differentiates the *continuous* quantities instead (docs/sensitivity.md):

- :func:`relaxed_state`: the relaxed displacements ``u*(K, G, p)`` at fixed ``phi``. The
  derivative follows from the implicit function theorem on the equilibrium condition
  ``dJ~/du (u*, theta) = 0``: ``du* = -H^{-1} (d/dtheta dJ~/du) dtheta``, with ``H`` the Hessian
  of ``J~`` over the free vertices. ``H`` is never formed: the system is solved by preconditioned
  conjugate gradients on Hessian-vector products (``jax.jvp`` of ``jax.grad``), preconditioned
  with the exact inverse of the uniform-state Hessian (:mod:`jaxcrack.precond`). The tangent is
  a ``lax.custom_linear_solve`` inside a ``jax.custom_jvp``, so forward mode (``jax.jvp``,
  ``jax.jacfwd``) and reverse mode (``jax.grad``, ``jax.vjp``, by JAX's transposition of the
  linear solve) both work.
- :func:`relaxed_energy`: ``J*(theta) = J~(u*(theta), theta)`` with the envelope theorem,
  ``dJ*/dtheta = dJ~/dtheta`` at fixed ``u*``, for ``K``, ``G``, ``p`` and ``gamma`` (per cell).
- :func:`next_event_pressure`: the smallest ``p' >= p`` at which an interface cell becomes
  unstable on the relaxed branch at fixed ``phi``, found on continuous ``p`` (not the grid), with
  its derivative from the implicit function theorem on ``p (1 + tr U_m(p; theta)) = gamma_m``.
- :func:`onset_pressure` and :func:`gamma_parameter`: the closed forms of eqs. (air invasion
  condition), (Ua) and (Gamma) with exact derivatives.

**Zero-stiffness directions.** A vertex whose cells all have ``g(tr U) = 0`` (cells expanded
beyond ``tr U = 1/b``, which for an equilibrium means dry cells) does not enter ``J~`` to second
order: ``H`` has zero rows and columns there and ``u*`` is not unique (any displacement of such a
vertex that keeps its cells expanded costs nothing). The right-hand side has no component on
these degrees of freedom either (``J~`` does not depend on them for any ``theta``). By default
(``mask_unsupported=True``) they are removed explicitly: the system is solved on the supported
degrees of freedom, and the tangent of an unsupported vertex is defined as 0 ("what nothing holds
does not move"). The quantities that decide flips -- ``tr U`` of wet cells and the margins of
interface cells whose vertices are all supported -- do not depend on this choice; the tests check
that they agree with an unmasked solve with a ridge ``1e-10`` or ``1e-8``
(``mask_unsupported=False, ridge=...``).

**What is not differentiable.** The choice of the flipped cell (an argmax over margins, see
:func:`flip_cell`), the cell index of the next event, and ``phi`` itself. Differentiating through
them raises :class:`NotDifferentiableError` instead of returning silent zeros. To hold a flip
choice fixed on purpose, pass ``lax.stop_gradient`` of the inputs.

Everything here is a pure function: it jits, and it vmaps over batches of ``(K, G)``
(``Params(K, G, ...)`` built inside the vmapped function). float64 is required.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import analytic
from ._checks import require_x64
from .flip_rule import interface_masks, most_unstable
from .implicit import (
    N_STATIC,
    NotDifferentiableError,
    all_symbolic_zero,
    as_f64,
    call_primal,
    dgrad,
    free_trace,
    hessian_solve,
    implicit_displacements,
    implicit_state,
    instantiate,
    params64,
    reject_phi,
    state_tangent,
    stop_gradient64,
    supported_dofs,
    tangent_options,
)
from .lattice import TriangularLattice
from .mechanics import energy, free_to_full, full_to_free, volumetric_strain
from .options import DEFAULT_SOLVER, RelaxOptions
from .params import Params
from .relaxation import relax_free

__all__ = [
    "SENSITIVITY_GTOL",
    "NotDifferentiableError",
    "NextEvent",
    "relaxed_state",
    "relaxed_energy",
    "implicit_displacements",
    "next_event_pressure",
    "onset_pressure",
    "gamma_parameter",
    "flip_cell",
    "supported_dofs",
]

#: Default force tolerance of the relaxations here: tighter than the run default
#: :data:`jaxcrack.options.DEFAULT_GTOL`
#: because an implicit derivative is only as good as the equilibrium it linearises.
SENSITIVITY_GTOL = 1e-11


_FLIP_MESSAGE = (
    "flip_cell: the choice of the flipped cell (the argmax of |s_m| over unstable interface "
    "cells, eq. wet/dry rule:elastic) is piecewise constant in K, G, p and gamma; its derivative "
    "is zero almost everywhere and does not exist where the choice switches, so it is refused "
    "rather than returned as silent zeros. Differentiate continuous quantities at fixed phi "
    "instead (relaxed_state, relaxed_energy, next_event_pressure). To hold the choice fixed on "
    "purpose, pass jax.lax.stop_gradient of the inputs to flip_cell."
)


def _relax_options(solver, gtol, maxiter) -> RelaxOptions:
    require_x64()
    return RelaxOptions(solver, gtol, maxiter)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _relax_jit(lattice, ropts, x0, phi, p, params):
    return relax_free(lattice, x0, phi, p, params, ropts)


def _relax_sg(lattice, ropts, u0, phi, p, params):
    """Relax on stop-gradient inputs: the primal only, compiled once per lattice and options."""
    args = stop_gradient64((full_to_free(lattice, u0), phi, p, params))
    return call_primal(_relax_jit, lattice, ropts, *args)


N_STATIC[_relax_jit] = 1


def relaxed_state(
    lattice: TriangularLattice,
    u0,
    phi,
    p,
    params: Params,
    *,
    solver: str = DEFAULT_SOLVER,
    gtol: float = SENSITIVITY_GTOL,
    maxiter: int | None = None,
    ridge: float = 0.0,
    mask_unsupported: bool = True,
    cg_rtol: float = 1e-12,
    cg_maxiter: int | None = None,
    return_info: bool = False,
):
    """The relaxed displacements ``u*`` ``(N, 2)`` at fixed ``phi`` and ``p``, differentiable.

    The primal is :func:`jaxcrack.relax.relax_free` from the warm start ``u0``. Derivatives with
    respect to ``p`` and ``params.K``, ``params.G`` follow from the implicit function theorem
    (forward and reverse mode, ``jax.jacfwd`` and ``jax.grad`` alike); ``gamma`` does not enter
    ``u*``, and the warm start ``u0`` has derivative 0 (the minimum does not depend on where the
    descent started, as long as it stays in the same basin). Differentiating with respect to
    ``phi`` raises :class:`NotDifferentiableError`.

    Args:
      lattice, u0, phi, p, params: as for :func:`jaxcrack.relax`.
      solver, gtol, maxiter: relaxation options (static); ``gtol`` defaults to 1e-11.
      ridge: relative Tikhonov term ``ridge * k0 * I`` added to the Hessian in the tangent solve
        (``k0`` the largest per-cell stiffness of the uniform state). Default 0.
      mask_unsupported: solve only on the supported degrees of freedom and give unsupported
        vertices (bordered only by expanded, zero-stiffness cells) tangent 0. Default True.
      cg_rtol, cg_maxiter: conjugate-gradient tolerance ``|r| <= cg_rtol |b|`` and cap
        (default ``max(200, 4 n)``). A failed solve or negative curvature gives NaN tangents.
      return_info: also return the :class:`~jaxcrack.relax.RelaxInfo` of the relaxation.
    Returns:
      ``u`` ``(N, 2)``, or ``(u, info)``.
    """
    require_x64()
    ropts = _relax_options(solver, gtol, maxiter)
    lopts, reg = tangent_options(ridge, mask_unsupported, cg_rtol, cg_maxiter)
    phi, p, params = as_f64(phi), as_f64(p), params64(params)
    x, info = _relax_sg(lattice, ropts, as_f64(u0), phi, p, params)
    u = free_to_full(lattice, implicit_state(lattice, lopts, x, phi, p, params, reg))
    return (u, info) if return_info else u


# --------------------------------------------------------------------------------------------
# Relaxed energy with the envelope theorem
# --------------------------------------------------------------------------------------------


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _envelope(lattice, u, phi, p, gamma, params):
    return energy(lattice, u, phi, p, gamma, params)


def _envelope_jvp(lattice, primals, tangents):
    u, phi, p, gamma, params = primals
    _, tphi, tp, tgamma, tparams = tangents  # u is a minimiser: its tangent drops out
    reject_phi(tphi)
    tp, tgamma, tparams = instantiate((tp, tgamma, tparams), (p, gamma, params))
    return jax.jvp(
        lambda p_, g_, prm_: energy(lattice, u, phi, p_, g_, prm_),
        (p, gamma, params),
        (tp, tgamma, tparams),
    )


_envelope.defjvp(_envelope_jvp, symbolic_zeros=True)


def relaxed_energy(
    lattice: TriangularLattice,
    u0,
    phi,
    p,
    gamma,
    params: Params,
    *,
    solver: str = DEFAULT_SOLVER,
    gtol: float = SENSITIVITY_GTOL,
    maxiter: int | None = None,
    return_state: bool = False,
):
    """The relaxed energy ``J*(theta) = min_u J~(u; phi, p, gamma, K, G)`` of eq.
    (J:elastic:scaled), with envelope-theorem derivatives.

    Since ``dJ~/du = 0`` at the minimiser, ``dJ*/dtheta = dJ~/dtheta`` at fixed ``u*`` for
    ``theta`` = ``p``, ``K``, ``G`` and ``gamma`` (per cell: ``dJ*/dgamma_m = dV phi_m``). No
    linear solve is needed. The error of the derivative is ``O(gtol |du*/dtheta|)``.
    Differentiating with respect to ``phi`` raises :class:`NotDifferentiableError`.

    Returns ``J*`` (scalar), or ``(J*, u*, info)`` with ``return_state`` (``u*`` carries no
    derivative there; use :func:`relaxed_state` for that).
    """
    require_x64()
    ropts = _relax_options(solver, gtol, maxiter)
    phi, p, gamma, params = as_f64(phi), as_f64(p), as_f64(gamma), params64(params)
    x, info = _relax_sg(lattice, ropts, as_f64(u0), phi, p, params)
    u = free_to_full(lattice, x)
    J = _envelope(lattice, u, phi, p, gamma, params)
    return (J, u, info) if return_state else J


# --------------------------------------------------------------------------------------------
# Next-event pressure
# --------------------------------------------------------------------------------------------


class NextEvent(NamedTuple):
    """The next flip on the relaxed branch at fixed ``phi`` (see :func:`next_event_pressure`).

    p: the event pressure (differentiable in K, G, gamma; ``inf``, with NaN derivatives, if no
    event is found);
    cell: the cell that becomes unstable (int, not differentiable); u: ``(N, 2)`` relaxed state
    at ``p`` (differentiable: the total derivative along the branch); margin: ``s_cell`` at
    ``p`` (about 0 unless immediate); immediate: a cell was already unstable at the starting
    pressure (then ``p`` is the starting pressure and ``cell`` the most unstable cell); found:
    an event exists on the branch; converged: the root and every relaxation met their
    tolerances; iterations: corrector (Newton) iterations.
    """

    p: jax.Array
    cell: jax.Array
    u: jax.Array
    margin: jax.Array
    immediate: jax.Array
    found: jax.Array
    converged: jax.Array
    iterations: jax.Array


def _homogeneous_crossing(t, gamma, p, nu, wet, iterations=60):
    """Per cell, the smallest ``p' >= p`` with ``s_m(p') = 0`` if ``tr U_m`` scales as
    ``(p'/p)^(1/nu) t`` (the exact branch of the homogeneous energy). ``wet`` selects the
    crossing from below (wet cells, ``s`` rising through 0); otherwise from above (dry cells).
    Returns ``(M,)`` pressures, ``inf`` where there is no crossing.

    With ``q = (p'/p)^(1/nu)``: ``h(q) = q^nu (1 + q t) - gamma/p``; for ``t < 0`` it peaks at
    ``q_pk = -nu / ((nu+1) t)`` and is negative again at ``q = -1/t``.
    """
    r = gamma / p
    one = jnp.ones_like(t)

    def h(q):
        return q**nu * (1.0 + q * t) - r

    def dh(q):
        return nu * q ** (nu - 1.0) + (nu + 1.0) * t * q**nu

    neg = t < 0
    t_neg = jnp.where(neg, t, -1.0)
    q_pk = jnp.where(neg, -nu / ((nu + 1.0) * t_neg), jnp.inf)
    q_end = jnp.where(neg, -1.0 / t_neg, jnp.inf)
    # Wet: h rises from h(1) < 0; the root lies in [1, q_pk] (t < 0) or [1, r^(1/nu)] (t >= 0).
    w_hi = jnp.where(neg, q_pk, jnp.maximum(1.0, r ** (1.0 / nu)))
    w_ok = (h(one) < 0) & (w_hi > 1.0) & (h(jnp.where(jnp.isfinite(w_hi), w_hi, 1.0)) >= 0)
    # Dry: h falls from h(1) > 0 only beyond the peak (t < 0): root in [max(1, q_pk), -1/t].
    d_lo = jnp.where(neg, jnp.maximum(1.0, q_pk), 1.0)
    d_ok = neg & (h(one) > 0) & (h(d_lo) > 0)
    lo = jnp.where(wet, 1.0, d_lo)
    hi = jnp.where(wet, jnp.where(w_ok, w_hi, 2.0), jnp.where(d_ok, q_end, 2.0))
    ok = jnp.where(wet, w_ok, d_ok)
    up = jnp.where(wet, 1.0, -1.0)  # orient h so that it rises through the root
    q = 0.5 * (lo + hi)
    for _ in range(iterations):
        f = up * h(q)
        lo = jnp.where(f < 0, q, lo)
        hi = jnp.where(f >= 0, q, hi)
        d = up * dh(q)
        newton = q - f / jnp.where(d > 0, d, 1.0)
        inside = (newton > lo) & (newton < hi) & (d > 0)
        q = jnp.where(inside, newton, 0.5 * (lo + hi))
    return jnp.where(ok, p * q**nu, jnp.inf)


class _NState(NamedTuple):
    p_eval: jax.Array  # pressure to evaluate next
    x: jax.Array  # relaxed state at p_x
    p_x: jax.Array
    lo: jax.Array  # largest pressure known stable
    hi: jax.Array  # smallest pressure known unstable
    it: jax.Array
    done: jax.Array
    found: jax.Array
    immediate: jax.Array
    conv: jax.Array


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _next_event_primal(lattice, ropts, lopts, max_iter, ptol, x0, phi, p0, gamma, params, reg):
    """The event search (primal only, no derivatives), compiled once per lattice and options.

    Iteration 0 relaxes at ``p0`` (a no-op for a relaxed start), checks for an immediate event
    and makes the homogeneity prediction; the following iterations are the Newton corrector.
    Returns ``(p*, cell, x(p*), immediate, found, converged, iterations)``.
    """
    nu = params.nu
    wet_if, dry_if = interface_masks(lattice, phi)
    iface = wet_if | dry_if
    sign = jnp.where(wet_if, 1.0, -1.0)
    zeros_params = jax.tree.map(jnp.zeros_like, params)

    def cond(s):
        return ~s.done & (s.it <= max_iter)

    def body(s):
        p = s.p_eval
        first = s.it == 0
        scale = (p / s.p_x) ** (1.0 / nu)  # exact for the homogeneous energy
        x, info = relax_free(lattice, s.x * scale, phi, p, params, ropts)
        tr = free_trace(lattice, x)
        sm = p * (1.0 + tr) - gamma
        # F_m >= 0 means unstable: s_m for wet, -s_m for dry interface cells.
        F = jnp.where(iface, sign * sm, -jnp.inf)
        immediate = first & jnp.any((wet_if & (sm >= 0)) | (dry_if & (sm < 0)))
        dx = state_tangent(lattice, lopts, reg, x, phi, p, params, jnp.ones_like(p), zeros_params)
        dF = sign * ((1.0 + tr) + p * free_trace(lattice, dx))
        unstable = jnp.max(F) >= 0
        lo = jnp.where(unstable, s.lo, jnp.maximum(s.lo, p))
        hi = jnp.where(unstable, jnp.minimum(s.hi, p), s.hi)
        # Newton on the lower envelope of the per-cell linear models F_m + dF_m (p' - p) ...
        cand = jnp.where(iface & (dF > 0), p - F / jnp.where(dF > 0, dF, 1.0), jnp.inf)
        newton = jnp.min(cand)
        safe = (newton > lo) & (newton < hi) & jnp.isfinite(newton)
        newton = jnp.where(safe | ~jnp.isfinite(hi), newton, 0.5 * (lo + hi))
        # ... after a first step to the closed-form homogeneity prediction.
        pred = _homogeneous_crossing(tr, gamma, p, nu, wet_if)
        pred = jnp.min(jnp.where(iface, pred, jnp.inf))
        p_new = jnp.where(first, pred, newton)
        lost = ~jnp.isfinite(p_new) & ~unstable  # no cell approaches instability (any more)
        small = ~first & ((jnp.abs(p_new - p) <= ptol * p) | (hi - lo <= ptol * p))
        done = immediate | small | lost | ~jnp.all(jnp.isfinite(x))
        return _NState(
            p_eval=jnp.where(done, p, p_new),
            x=x,
            p_x=p,
            lo=lo,
            hi=hi,
            it=s.it + 1,
            done=done,
            found=s.found & ~lost,
            immediate=immediate,
            conv=s.conv & info.converged,
        )

    init = _NState(
        p_eval=p0,
        x=x0,
        p_x=p0,
        lo=p0,
        hi=jnp.asarray(jnp.inf, jnp.float64),
        it=jnp.array(0),
        done=jnp.array(False),
        found=jnp.array(True),
        immediate=jnp.array(False),
        conv=jnp.array(True),
    )
    s = lax.while_loop(cond, body, init)
    u = free_to_full(lattice, s.x)
    sm = s.p_x * (1.0 + free_trace(lattice, s.x)) - gamma
    F = jnp.where(iface, sign * sm, -jnp.inf)
    _, cell_now, _ = most_unstable(lattice, u, phi, s.p_x, gamma)
    cell = jnp.where(s.immediate, cell_now, jnp.argmax(F))
    conv = s.conv & s.done & s.found & jnp.all(jnp.isfinite(s.x))
    p_star = jnp.where(s.found, s.p_x, jnp.inf)
    return p_star, cell, s.x, s.immediate, s.found, conv, jnp.maximum(s.it - 1, 0)


N_STATIC[_next_event_primal] = 4


@functools.partial(jax.jit, static_argnums=(0, 1))
def _event_adjoint(lattice, lopts, x, cell, phi, p_star, params, reg):
    """Primal parts of the event-pressure tangent: the adjoint ``lam = H^{-1} d tr_m/dx`` and
    ``dF/dp = 1 + tr_m + p* dtr_m/dp``."""
    w = jax.grad(lambda y: free_trace(lattice, y)[cell])(x)
    lam = hessian_solve(lattice, lopts, reg, x, phi, p_star, params, w)
    zeros_params = jax.tree.map(jnp.zeros_like, params)
    dtr_dp = -jnp.vdot(lam, dgrad(lattice, x, phi, p_star, params, 1.0, zeros_params))
    dF_dp = 1.0 + free_trace(lattice, x)[cell] + p_star * dtr_dp
    return lam, dF_dp


N_STATIC[_event_adjoint] = 1


@functools.partial(jax.jit, static_argnums=(0,))
def _event_tangent(lattice, lam, dF_dp, x, cell, phi, p_star, params, tparams, tgamma):
    """Linear in ``(tparams, tgamma)``: ``-(p* dtr_m - dgamma_m) / (dF/dp)`` with
    ``dtr_m = -lam . d(dJ~/dx)/dtheta``."""
    dg = dgrad(lattice, x, phi, p_star, params, jnp.zeros_like(p_star), tparams)
    dF = -p_star * jnp.vdot(lam, dg) - tgamma[cell]
    return -dF / dF_dp


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _event_pressure(lattice, lopts, p_star, x, cell, immediate, phi, p, gamma, params, reg):
    return p_star


def _event_pressure_jvp(lattice, lopts, primals, tangents):
    p_star, x, cell, immediate, phi, p, gamma, params, reg = primals
    _, _, _, _, tphi, tp, tgamma, tparams, _ = tangents
    reject_phi(tphi)
    tp, tgamma, tparams = instantiate((tp, tgamma, tparams), (p, gamma, params))
    # Implicit function theorem on F(p*, theta) = p* (1 + tr U_m(p*; theta)) - gamma_m = 0 with
    # one adjoint solve: dtr_m = w . du, du = -H^{-1} dg  =>  dtr_m = -lam . dg, H lam = w.
    lam, dF_dp = call_primal(_event_adjoint, lattice, lopts, x, cell, phi, p_star, params, reg)
    t_branch = _event_tangent(lattice, lam, dF_dp, x, cell, phi, p_star, params, tparams, tgamma)
    return p_star, jnp.where(immediate, tp, t_branch)


_event_pressure.defjvp(_event_pressure_jvp, symbolic_zeros=True)


def next_event_pressure(
    lattice: TriangularLattice,
    u,
    phi,
    p,
    gamma,
    params: Params,
    *,
    solver: str = DEFAULT_SOLVER,
    gtol: float = SENSITIVITY_GTOL,
    maxiter: int | None = None,
    ptol: float = 1e-13,
    max_newton: int = 30,
    ridge: float = 0.0,
    mask_unsupported: bool = True,
    cg_rtol: float = 1e-12,
    cg_maxiter: int | None = None,
) -> NextEvent:
    """The smallest ``p' >= p`` at which an interface cell becomes unstable at fixed ``phi``.

    Starting from the state ``u`` at ``p`` (relaxed again first, a no-op if it already is the
    relaxed state), the relaxed branch ``u(p')`` is followed on continuous ``p'`` (not the grid
    ``n dp``):

    1. predictor: the homogeneity of the energy, ``u(p') = (p'/p)^(1/nu) u(p)``, exact wherever
       no cell lies in the smoothing band ``|b tr U| < 1``, gives per-cell crossing pressures of
       ``s_m = 0`` in closed form; the smallest is the first estimate;
    2. corrector: Newton iterations on the lower envelope of the instabilities
       ``F_m = +s_m`` (wet interface) / ``-s_m`` (dry interface), each at a relaxed state (warm
       started by the same scaling) with the exact slope ``dF_m/dp`` from one implicit tangent
       solve, safeguarded by bisection between the largest stable and smallest unstable
       pressures seen; it stops when the Newton correction is below ``ptol p``.

    The derivative follows from the implicit function theorem on
    ``p* (1 + tr U_m(p*; K, G)) = gamma_m`` for the critical cell ``m``::

        dp*/dtheta   = -p* (dtr U_m/dtheta) / (1 + tr U_m + p* dtr U_m/dp),
        dp*/dgamma_m =                    1 / (1 + tr U_m + p* dtr U_m/dp),

    evaluated with one adjoint Hessian solve. ``dp*/dp = 0`` (the start does not matter) unless
    a cell is already unstable at ``p`` (``immediate``; then ``p* = p``). The cell index and the
    choice of the critical cell are not differentiable. ``u`` and ``p`` of the result carry the
    total derivative along the branch, ``du/dtheta + du/dp dp*/dtheta``.

    Args:
      u: ``(N, 2)`` relaxed displacements at ``p``; phi, gamma: ``(M,)``; p: scalar.
      ptol: relative tolerance of the root in ``p``.
      max_newton: cap on the corrector iterations.
      Other options as for :func:`relaxed_state`.
    Returns:
      :class:`NextEvent`.
    """
    require_x64()
    ropts = _relax_options(solver, gtol, maxiter)
    lopts, reg = tangent_options(ridge, mask_unsupported, cg_rtol, cg_maxiter)
    if not (isinstance(ptol, float) and 0 < ptol < 1):
        raise ValueError(f"ptol must be a float in (0, 1), got {ptol!r}")
    if isinstance(max_newton, bool) or not isinstance(max_newton, int) or max_newton < 1:
        raise ValueError(f"max_newton must be an integer >= 1, got {max_newton!r}")
    u, phi, p, gamma, params = as_f64(u), as_f64(phi), as_f64(p), as_f64(gamma), params64(params)
    primal_args = stop_gradient64((full_to_free(lattice, u), phi, p, gamma, params))
    p_star, cell, x, immediate, found, conv, it = call_primal(
        _next_event_primal, lattice, ropts, lopts, max_newton, ptol, *primal_args, reg
    )
    p_out = _event_pressure(lattice, lopts, p_star, x, cell, immediate, phi, p, gamma, params, reg)
    u_out = free_to_full(lattice, implicit_state(lattice, lopts, x, phi, p_out, params, reg))
    margin = (p_out * (1.0 + volumetric_strain(lattice, u_out)) - gamma)[cell]
    return NextEvent(p_out, cell, u_out, margin, immediate, found, conv, it)


# --------------------------------------------------------------------------------------------
# Closed forms: onset pressure and Gamma
# --------------------------------------------------------------------------------------------


def _drive(p, K, G, gamma_min, nu):
    return p * (1.0 + analytic.U_a(p, K, G, nu)) - gamma_min


def _onset_value(K, G, gamma_min, nu):
    """The value of :func:`jaxcrack.analytic.onset_pressure` (its Newton iterations are not
    differentiated: :func:`_onset` supplies the implicit derivative)."""
    return analytic.onset_pressure(K, G, nu=nu, gamma_min=gamma_min)


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _onset(K, G, gamma_min, nu):
    return _onset_value(K, G, gamma_min, nu)


def _onset_jvp(nu, primals, tangents):
    K, G, gamma_min = primals
    p = _onset_value(K, G, gamma_min, nu)
    # Implicit function theorem on F = p (1 + U_a(p; K, G)) - gamma_min = 0.
    dF = jax.jvp(lambda k, g, gm: _drive(p, k, g, gm, nu), primals, tangents)[1]
    dF_dp = 1.0 + analytic.U_a(p, K, G, nu) * (1.0 + 1.0 / nu)
    return p, -dF / dF_dp


_onset.defjvp(_onset_jvp)


def onset_pressure(K, G, dgamma=None, nu: float = 2.0, *, gamma_min=None):
    """Onset pressure of a fresh layer, ``p (1 + U_a(p)) = gamma_min`` (eqs. air invasion
    condition and Ua), with the exact derivative of the implicit function theorem::

        dp/dtheta = -p (dU_a/dtheta) / (1 + (1 + 1/nu) U_a),   dp/dgamma_min = 1 / (same).

    The value is that of :func:`jaxcrack.analytic.onset_pressure` (``gamma_min = 1 - dgamma``
    by default); the derivative does not go through its Newton iterations. ``nan`` (value
    and derivative) where air never invades. Broadcasts
    over ``K``, ``G``, ``gamma_min``; jit/vmap/grad/jacfwd all apply.
    """
    require_x64()
    if gamma_min is None:
        if dgamma is None:
            raise ValueError("onset_pressure needs dgamma or gamma_min")
        gamma_min = 1.0 - as_f64(dgamma)
    K, G, gamma_min = jnp.broadcast_arrays(as_f64(K), as_f64(G), as_f64(gamma_min))
    return _onset(K, G, gamma_min, float(nu))


def gamma_parameter(K, G, dgamma, p=None, nu: float = 2.0):
    """``Gamma = K^(1/nu) dgamma / (g_nu(G/K) p^(1 + 1/nu))``, eq. (Gamma), differentiable.

    ``p`` defaults to :func:`onset_pressure` (``gamma_min = 1 - dgamma``), whose derivative is
    the implicit one, so ``jax.grad`` of Gamma with respect to ``K``, ``G`` and ``dgamma`` is
    exact (plain autodiff of the closed form otherwise).
    """
    require_x64()
    if p is None:
        p = onset_pressure(K, G, dgamma, nu)
    return analytic.gamma_parameter(as_f64(K), as_f64(G), as_f64(dgamma), p=as_f64(p), nu=nu)


# --------------------------------------------------------------------------------------------
# The discrete flip choice: refused by differentiation
# --------------------------------------------------------------------------------------------


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _flip(lattice, u, phi, p, gamma):
    any_u, cell, _ = most_unstable(lattice, u, phi, p, gamma)
    new = jnp.where(any_u, phi.at[cell].set(1.0 - phi[cell]), phi)
    return new, cell, any_u


def _zero_tangent(x):
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, jax.dtypes.float0)


def _flip_jvp(lattice, primals, tangents):
    if not all_symbolic_zero(tangents):
        raise NotDifferentiableError(_FLIP_MESSAGE)
    out = _flip(lattice, *primals)
    return out, jax.tree.map(_zero_tangent, out)


_flip.defjvp(_flip_jvp, symbolic_zeros=True)


def flip_cell(lattice: TriangularLattice, u, phi, p, gamma):
    """Flip the most unstable interface cell (procedure P3, eq. wet/dry rule:elastic).

    Returns ``(phi_new, cell, flipped)``: the new ``(M,)`` mask (unchanged when no cell is
    unstable), the chosen cell and whether a flip happened. This is the argmax choice of
    :func:`jaxcrack.invasion.most_unstable`; it has no derivative, and differentiating through it
    (with respect to ``u``, ``p`` or ``gamma``, or anything they depend on) raises
    :class:`NotDifferentiableError`. Apply ``jax.lax.stop_gradient`` to the inputs to hold the
    choice fixed deliberately.
    """
    require_x64()
    return _flip(lattice, as_f64(u), as_f64(phi), as_f64(p), as_f64(gamma))
