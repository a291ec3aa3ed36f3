"""Implicit derivatives of relaxed states: the building blocks of :mod:`jaxcrack.sensitivity`.

At a minimum ``u*`` of ``J~`` the equilibrium ``dJ~/du (u*, theta) = 0`` gives
``du* = -H^{-1} (d/dtheta dJ~/du) dtheta`` (implicit function theorem), ``H`` the free-vertex
Hessian. :func:`implicit_displacements` attaches this derivative to an already relaxed state;
``H`` is never formed: the system is solved by preconditioned conjugate gradients on
Hessian-vector products (:func:`hessian_solve`, a ``lax.custom_linear_solve``, so forward and
reverse mode both work), preconditioned with the uniform-state operator of
:mod:`jaxcrack.precond`. Zero-stiffness vertices are masked (:func:`supported_dofs`); see the
docstring of :mod:`jaxcrack.sensitivity`.

The names here are public so that :mod:`jaxcrack.sensitivity` and :mod:`jaxcrack.relaxation`
can share them; the package's own top level re-exports only the user-facing ones.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_derivatives import SymbolicZero

from . import precond
from ._checks import is_concrete, require_x64
from .lattice import TriangularLattice
from .mechanics import free_to_full, full_to_free, mechanical_energy, smoothed_g, volumetric_strain
from .params import Params

__all__ = [
    "NotDifferentiableError",
    "PHI_MESSAGE",
    "TangentOptions",
    "tangent_options",
    "params64",
    "stop_gradient64",
    "N_STATIC",
    "call_primal",
    "is_symbolic_zero",
    "all_symbolic_zero",
    "instantiate",
    "reject_phi",
    "as_f64",
    "free_energy",
    "free_grad",
    "free_trace",
    "supported_dofs",
    "stiffness_scale",
    "pcg",
    "hessian_solve",
    "dgrad",
    "state_tangent",
    "state_tangent_jit",
    "implicit_state",
    "implicit_displacements",
]


class NotDifferentiableError(TypeError):
    """A derivative was requested of a discrete choice (a flip, a cell index, ``phi``)."""


PHI_MESSAGE = (
    "phi is a discrete 0/1 mask: jaxcrack.sensitivity does not differentiate with respect to it. "
    "The relaxed state and the event pressures are differentiable in K, G, p and gamma at fixed "
    "phi only. (The first-order energy change of flipping cell m is -dV * s_m, with s_m from "
    "jaxcrack.margins.) If phi was computed from differentiated inputs, wrap it in "
    "jax.lax.stop_gradient to hold the flip sequence fixed."
)

# --------------------------------------------------------------------------------------------
# Options and helpers
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TangentOptions:
    """Static options of the tangent (Hessian) solves. (``ridge`` and the mask switch are traced
    arguments, ``reg``, so that changing them does not recompile.)"""

    cg_rtol: float = 1e-12
    cg_maxiter: int | None = None


def tangent_options(ridge, mask_unsupported, cg_rtol, cg_maxiter):
    """``(static options, reg)`` with ``reg = [ridge, mask_unsupported]`` a float64 array."""
    require_x64()
    if not (isinstance(ridge, (int, float)) and ridge >= 0):
        raise ValueError(f"ridge must be a float >= 0, got {ridge!r}")
    if not (isinstance(cg_rtol, (int, float)) and 0 < cg_rtol < 1):
        raise ValueError(f"cg_rtol must be a float in (0, 1), got {cg_rtol!r}")
    if cg_maxiter is not None and (
        isinstance(cg_maxiter, bool) or not isinstance(cg_maxiter, int) or cg_maxiter < 1
    ):
        raise ValueError(f"cg_maxiter must be an integer >= 1, got {cg_maxiter!r}")
    reg = jnp.array([float(ridge), float(bool(mask_unsupported))], dtype=jnp.float64)
    return TangentOptions(float(cg_rtol), cg_maxiter), reg


def params64(params: Params) -> Params:
    """The same parameters with float64 array leaves (one jit cache entry for all values)."""
    return jax.tree.map(lambda v: jnp.asarray(v, dtype=jnp.float64), params)


def stop_gradient64(tree):
    """``stop_gradient`` and float64 arrays: the primal inputs of a compiled solver call.

    The conversion comes after ``stop_gradient`` because the primal of a traced Python scalar
    is a weakly typed literal, which would give a second jit cache entry.
    """
    return jax.tree.map(lambda v: jnp.asarray(lax.stop_gradient(v), dtype=jnp.float64), tree)


# Number of static arguments after the lattice, per primal solver called via call_primal.
N_STATIC: dict = {}


def call_primal(fn, lattice, *args):
    """Call a jitted primal solver ``fn(lattice, *statics, *arrays)`` on stop-gradient inputs.

    When the inputs are concrete (an eager ``jax.grad`` / ``jax.jacfwd``), the ahead-of-time
    compiled executable is called directly, so one compilation serves every transformation;
    a plain call inside ``jax.jacfwd`` would otherwise compile the solver again for the vmap
    context even though none of its inputs is batched. Under an outer ``jit`` the inputs are
    tracers and the call is inlined as usual.
    """
    n_static = N_STATIC[fn]
    statics, arrays = args[:n_static], args[n_static:]
    if not is_concrete(arrays):
        return fn(lattice, *statics, *arrays)
    avals = tuple(
        jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)) for a in jax.tree.leaves(arrays)
    )
    return _compiled_primal(fn, lattice, statics, jax.tree.structure(arrays), avals)(*arrays)


@functools.lru_cache(maxsize=64)
def _compiled_primal(fn, lattice, statics, treedef, avals):
    arrays = jax.tree.unflatten(treedef, avals)
    return fn.lower(lattice, *statics, *arrays).compile()


def is_symbolic_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def all_symbolic_zero(tree) -> bool:
    return all(is_symbolic_zero(t) for t in jax.tree.leaves(tree, is_leaf=is_symbolic_zero))


def instantiate(tangent, primal):
    """Replace symbolic zeros in a tangent pytree by zero arrays shaped like the primal."""
    return jax.tree.map(
        lambda t, x: jnp.zeros(jnp.shape(x), jnp.result_type(x)) if is_symbolic_zero(t) else t,
        tangent,
        primal,
        is_leaf=is_symbolic_zero,
    )


def reject_phi(tphi) -> None:
    if not all_symbolic_zero(tphi):
        raise NotDifferentiableError(PHI_MESSAGE)


def as_f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


def free_energy(lattice, x, phi, p, params):
    return mechanical_energy(lattice, free_to_full(lattice, x), phi, p, params)


def free_grad(lattice, x, phi, p, params):
    return jax.grad(free_energy, argnums=1)(lattice, x, phi, p, params)


def free_trace(lattice, x):
    return volumetric_strain(lattice, free_to_full(lattice, x))


def supported_dofs(lattice: TriangularLattice, u, params: Params):
    """``(2 N_free,)`` float mask of the free degrees of freedom that carry stiffness.

    A vertex is *unsupported* when every cell around it has ``g(tr U) = 0`` (``b tr U >= 1``, an
    expanded cell with ``f~_e = 0``): ``J~`` does not depend on it to second order and the
    Hessian has zero rows and columns there. Both components of such a vertex get 0, all others 1.
    """
    require_x64()
    u = jnp.asarray(u)
    if u.ndim == 1:
        u = free_to_full(lattice, u)
    tr = volumetric_strain(lattice, u)
    stiff = (smoothed_g(tr, params.nu, params.b) > 0).astype(jnp.int32)
    cells = jnp.asarray(lattice.cells).reshape(-1)
    per_vertex = jnp.zeros(lattice.num_vertices, jnp.int32).at[cells].max(jnp.repeat(stiff, 3))
    free = per_vertex[: lattice.num_free_vertices].astype(jnp.float64)
    return jnp.repeat(free, 2)


def stiffness_scale(lattice, p, params):
    """Largest eigenvalue of the per-cell gradient Hessian of the uniform state, times dV: the
    unit of the relative ``ridge``."""
    H = precond.uniform_gradient_hessian(lattice, p, params)[0, 0].reshape(4, 4)
    return lattice.dV * jnp.max(jnp.linalg.eigvalsh(0.5 * (H + H.T)))


def pcg(matvec, b, minv, rtol, maxiter):
    """Preconditioned conjugate gradients from ``x = 0`` (pure, jit/vmap-safe).

    Stops when ``|r|_2 <= rtol |b|_2``. Returns NaN if it meets a direction of non-positive
    curvature (the state is not a strict local minimum on the supported degrees of freedom, so
    the implicit derivative does not exist) or if the residual is still above ``1e-6 |b|`` after
    ``maxiter`` iterations.
    """
    bnorm = jnp.linalg.norm(b)
    tol = rtol * bnorm
    z = minv(b)
    rz = jnp.vdot(b, z)

    def cond(c):
        x, r, d, rz, k, bad = c
        return (jnp.linalg.norm(r) > tol) & (k < maxiter) & ~bad

    def body(c):
        x, r, d, rz, k, bad = c
        Ad = matvec(d)
        dAd = jnp.vdot(d, Ad)
        bad = ~(dAd > 0)
        alpha = rz / jnp.where(bad, 1.0, dAd)
        x = x + alpha * d
        r = r - alpha * Ad
        z = minv(r)
        rz_new = jnp.vdot(r, z)
        d = z + (rz_new / jnp.where(rz > 0, rz, 1.0)) * d
        return x, r, d, rz_new, k + 1, bad

    x, r, _, _, _, bad = lax.while_loop(cond, body, (jnp.zeros_like(b), b, z, rz, 0, False))
    failed = bad | (jnp.linalg.norm(r) > 1e-6 * bnorm)
    return jnp.where(failed, jnp.nan, x)


def hessian_solve(lattice, lopts: TangentOptions, reg, x, phi, p, params, rhs):
    """Solve ``H dx = rhs`` matrix-free, ``H`` the free-vertex Hessian of ``J~`` at ``x``.

    Written as ``lax.custom_linear_solve`` (symmetric), so it is linear in ``rhs`` and JAX can
    transpose it for reverse mode. With ``reg[1] > 0`` the unsupported degrees of freedom
    (:func:`supported_dofs`) are replaced by the identity, so the solve acts on the supported
    ones only and returns 0 on the others.
    """
    n = x.shape[0]
    mask = jnp.where(reg[1] > 0, supported_dofs(lattice, x, params), 1.0)
    ridge = reg[0] * stiffness_scale(lattice, p, params)
    factor = precond.factorize(lattice, precond.uniform_gradient_hessian(lattice, p, params))

    def grad_at(y):
        return free_grad(lattice, y, phi, p, params)

    def matvec(v):
        hv = jax.jvp(grad_at, (x,), (mask * v,))[1]
        return mask * hv + (1.0 - mask) * v + ridge * v

    def minv(r):
        return mask * precond.apply_inverse(lattice, factor, mask * r) + (1.0 - mask) * r

    maxiter = lopts.cg_maxiter if lopts.cg_maxiter is not None else max(200, 4 * n)

    def solve(mv, b):
        return pcg(mv, b, minv, lopts.cg_rtol, maxiter)

    return lax.custom_linear_solve(matvec, mask * rhs, solve, symmetric=True)


def dgrad(lattice, x, phi, p, params, tp, tparams):
    """``d(dJ~/dx)/dtheta . dtheta`` at fixed ``x``: linear in ``(tp, tparams)``."""
    return jax.jvp(
        lambda p_, prm_: free_grad(lattice, x, phi, p_, prm_), (p, params), (tp, tparams)
    )[1]


def state_tangent(lattice, lopts, reg, x, phi, p, params, tp, tparams):
    """``du* = -H^{-1} d(dJ~/du)/dtheta . dtheta`` for tangents ``tp`` (of p) and ``tparams``."""
    rhs = dgrad(lattice, x, phi, p, params, tp, tparams)
    return -hessian_solve(lattice, lopts, reg, x, phi, p, params, rhs)


# Jitted on its own so that an eager jax.grad / jax.jacfwd compiles only this (small) linear
# program and reuses the compiled relaxation for the primal.
state_tangent_jit = jax.jit(state_tangent, static_argnums=(0, 1))


# --------------------------------------------------------------------------------------------
# Relaxed state with implicit derivatives
# --------------------------------------------------------------------------------------------


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def implicit_state(lattice, lopts, x, phi, p, params, reg):
    return x


def _implicit_state_jvp(lattice, lopts, primals, tangents):
    x, phi, p, params, reg = primals
    # The tangent of x (a relaxed point) is not used, and reg is not a model parameter.
    _, tphi, tp, tparams, _ = tangents
    reject_phi(tphi)
    if is_symbolic_zero(tp) and all_symbolic_zero(tparams):
        return x, jnp.zeros_like(x)
    tp = instantiate(tp, p)
    tparams = instantiate(tparams, params)
    return x, state_tangent_jit(lattice, lopts, reg, x, phi, p, params, tp, tparams)


implicit_state.defjvp(_implicit_state_jvp, symbolic_zeros=True)


def implicit_displacements(
    lattice: TriangularLattice,
    u,
    phi,
    p,
    params: Params,
    *,
    ridge: float = 0.0,
    mask_unsupported: bool = True,
    cg_rtol: float = 1e-12,
    cg_maxiter: int | None = None,
):
    """Attach implicit-function derivatives to an already relaxed state ``u`` ``(N, 2)``.

    Returns ``u`` unchanged (bottom row zero), but differentiating the result with respect to
    ``p`` or ``params`` gives ``du*/dtheta`` of the equilibrium (see :func:`relaxed_state`).
    ``u`` must be a minimum of ``J~`` at ``(phi, p, params)``; its own tangent is ignored. This
    is the hook for making :func:`jaxcrack.relax` differentiable.
    """
    require_x64()
    lopts, reg = tangent_options(ridge, mask_unsupported, cg_rtol, cg_maxiter)
    x = lax.stop_gradient(full_to_free(lattice, as_f64(u)))
    x = implicit_state(lattice, lopts, x, as_f64(phi), as_f64(p), params64(params), reg)
    return free_to_full(lattice, x)
