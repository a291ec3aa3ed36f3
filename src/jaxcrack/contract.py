"""The solver contract: what every relaxation solver takes and returns.

A solver of the registry (:mod:`jaxcrack.solvers`) is a pure function
``solve(problem, x0, options) -> (x, RelaxInfo)``: ``problem`` a :class:`Problem` (the energy of
one relaxation and the data its preconditioners need), ``x0`` the ``(2 N_free,)`` warm start,
``options`` a :class:`~jaxcrack.options.RelaxOptions`. Every :class:`RelaxInfo` is built by
:func:`relax_info`, so all solvers report the same dtypes (int64 counters, float64 norm, bool),
which ``lax.cond`` and ``vmap`` over solvers need.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["RelaxInfo", "Problem", "relax_info", "combine_info", "no_relaxation", "inf_norm"]


class RelaxInfo(NamedTuple):
    """Diagnostics of one relaxation (scalars; batched under vmap).

    iterations: outer iterations; grad_evals: gradient evaluations (line search included);
    grad_norm: final ``max_n |dJ~/du_n|``; converged: ``grad_norm <= gtol`` and finite.
    """

    iterations: jax.Array
    grad_evals: jax.Array
    grad_norm: jax.Array
    converged: jax.Array


class Problem(NamedTuple):
    """One relaxation (procedure P1) on the free-vertex vector ``x`` ``(2 N_free,)``.

    lattice: the static :class:`~jaxcrack.lattice.TriangularLattice`; phi ``(M,)``, p (scalar)
    and params: the traced model data; fun: ``x -> J~``; grad_fn: ``x -> dJ~/dx``;
    value_and_grad_fn: ``x -> (J~, dJ~/dx)``.
    """

    lattice: Any
    phi: jax.Array
    p: jax.Array
    params: Any
    fun: Any
    grad_fn: Any
    value_and_grad_fn: Any


def inf_norm(g):
    """``max |g|``, the stopping measure of every solver."""
    return jnp.max(jnp.abs(g))


def relax_info(iterations, grad_evals, grad_norm, x, gtol) -> RelaxInfo:
    """The one constructor of :class:`RelaxInfo`: counters as int64, ``converged`` from
    ``grad_norm <= gtol`` and a finite ``x``."""
    grad_norm = jnp.asarray(grad_norm, jnp.float64)
    return RelaxInfo(
        jnp.asarray(iterations, jnp.int64),
        jnp.asarray(grad_evals, jnp.int64),
        grad_norm,
        (grad_norm <= gtol) & jnp.all(jnp.isfinite(x)),
    )


def combine_info(first: RelaxInfo, then: RelaxInfo) -> RelaxInfo:
    """The :class:`RelaxInfo` of a stage ``then`` run after an unconverged stage ``first``:
    counters add up, the norm is the smaller one (the composition keeps the better state), and
    convergence is that of ``then``."""
    return RelaxInfo(
        first.iterations + then.iterations,
        first.grad_evals + then.grad_evals,
        jnp.minimum(then.grad_norm, first.grad_norm),
        then.converged,
    )


def no_relaxation() -> RelaxInfo:
    """The :class:`RelaxInfo` of a relaxation that was not needed (nothing flipped)."""
    return RelaxInfo(
        jnp.zeros((), jnp.int64),
        jnp.zeros((), jnp.int64),
        jnp.zeros((), jnp.float64),
        jnp.ones((), jnp.bool_),
    )
