"""Mechanical relaxation (P1): minimise J~ over the free vertex displacements at fixed phi, p.

:func:`relax` is the validated public entry point; :func:`relax_free` is the traced building
block that the jitted event step and the sensitivities call. Both dispatch to the solver
registry (:mod:`jaxcrack.solvers`) with a :class:`~jaxcrack.options.RelaxOptions`, the static
argument and compile-cache key of every compiled relaxation.

Every solver stops on the same criterion, ``max_n |dJ~/du_n| <= gtol`` (an absolute force per
vertex, in units of ``v_w p_gamma`` per cell edge), and reports a
:class:`~jaxcrack.contract.RelaxInfo`. The default ``gtol`` is justified by the convergence
study in ``scripts/convergence_study.py`` (docs/convergence.md).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._checks import check_range, require_x64
from .contract import Problem, RelaxInfo
from .implicit import implicit_displacements
from .lattice import TriangularLattice
from .mechanics import free_to_full, full_to_free, mechanical_energy
from .options import RelaxOptions
from .params import Params
from .solvers import solve

__all__ = ["relax", "relax_free", "problem", "RelaxInfo"]

# The keyword defaults of relax are RelaxOptions' own.
_DEFAULTS = RelaxOptions()


def problem(lattice: TriangularLattice, phi, p, params: Params) -> Problem:
    """The :class:`~jaxcrack.contract.Problem` of relaxing ``J~`` at fixed ``phi`` ``(M,)``
    and ``p`` over the free-vertex vector ``x`` ``(2 N_free,)``."""
    phi = jnp.asarray(phi, dtype=jnp.float64)

    def fun(x):
        return mechanical_energy(lattice, free_to_full(lattice, x), phi, p, params)

    return Problem(lattice, phi, p, params, fun, jax.grad(fun), jax.value_and_grad(fun))


def relax_free(lattice, x0, phi, p, params, options: RelaxOptions):
    """Pure relaxation on the free-vertex vector ``x`` ``(2 N_free,)``; returns ``(x, info)``.

    Traced (jit/vmap-safe); ``options`` is static.
    """
    return solve(problem(lattice, phi, p, params), x0, options)


@functools.partial(jax.jit, static_argnames=("lattice", "options"))
def _relax_jit(lattice, u0, phi, p, params, options):
    x, info = relax_free(lattice, full_to_free(lattice, u0), phi, p, params, options)
    return free_to_full(lattice, x), info


def relax(
    lattice: TriangularLattice,
    u0,
    phi,
    p,
    params: Params,
    *,
    solver: str = _DEFAULTS.solver,
    gtol: float = _DEFAULTS.gtol,
    maxiter: int | None = None,
    options: RelaxOptions | None = None,
):
    """Relax the vertex displacements at fixed ``phi`` and ``p`` (procedure P1 of the paper).

    Args:
      lattice: :class:`TriangularLattice`.
      u0: ``(N, 2)`` warm start (bottom-row entries are ignored and returned as 0).
      phi: ``(M,)`` 0 wet / 1 dry.
      p: scalar pressure ``p~``.
      params: :class:`Params`.
      solver: one of :data:`~jaxcrack.options.SOLVERS`; ``"auto"`` picks the fastest accurate
        solver.
      gtol: stop when ``max_n |dJ~/du_n| <= gtol``.
      maxiter: iteration cap (default 20000).
      options: a whole :class:`~jaxcrack.options.RelaxOptions` instead of ``solver``, ``gtol``
        and ``maxiter`` (for the tunables of ``auto`` and the line search).
    Returns:
      ``(u, info)``: relaxed ``(N, 2)`` displacements and :class:`RelaxInfo`.

    Jit- and vmap-compatible; the function itself is jitted with the lattice and options static.
    Differentiable in ``p``, ``params.K`` and ``params.G`` through the implicit function theorem
    (:func:`jaxcrack.implicit.implicit_displacements`); ``u0`` and ``phi`` get no derivative.
    """
    require_x64()
    if options is None:
        options = RelaxOptions(solver, gtol, maxiter)
    elif not isinstance(options, RelaxOptions):
        raise ValueError(f"options must be a RelaxOptions, got {type(options).__name__}")
    # A NaN p would only show up as converged=False with a NaN norm.
    check_range("p", p, 0.0, np.inf, closed=(True, False))
    u0 = jnp.asarray(u0, dtype=jnp.float64)
    if u0.shape[-2:] != (lattice.num_vertices, 2):
        raise ValueError(f"u0 must have shape ({lattice.num_vertices}, 2), got {u0.shape}")
    phi = jnp.asarray(phi, dtype=jnp.float64)
    if phi.shape[-1:] != (lattice.num_cells,):
        raise ValueError(f"phi must have shape ({lattice.num_cells},), got {phi.shape}")
    # The solver loop is not differentiated; derivatives with respect to p, K and G come from
    # the implicit function theorem at the minimum, so jax.grad and jax.jacfwd of functions of
    # the relaxed state work.
    sg = lax.stop_gradient
    u, info = _relax_jit(lattice, sg(u0), sg(phi), sg(p), sg(params), options)
    return implicit_displacements(lattice, u, phi, p, params), info
