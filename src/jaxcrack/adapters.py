"""Library minimisers behind the solver contract: jaxopt (archived) and optax.

``"jaxopt-lbfgs"`` and ``"jaxopt-ncg"`` wrap jaxopt's LBFGS and NonlinearCG. jaxopt is archived
and warns on import, so it is imported lazily, with that warning filtered. Its stopping test is
on the l2 norm of the gradient, stricter than the max-norm test of the contract, and its
NonlinearCG clamps the squared gradient norm at 1e-6 (DESIGN.md section 3), so it degrades to
steepest descent once ``|g| < 1e-3``. ``"optax-lbfgs"`` runs ``optax.lbfgs`` with its zoom line
search inside a ``lax.while_loop``.
"""

from __future__ import annotations

import warnings

import jax.numpy as jnp
from jax import lax

from .contract import inf_norm, relax_info
from .lbfgs import MEMORY

__all__ = ["import_jaxopt", "jaxopt_minimize", "optax_minimize"]


def import_jaxopt():
    """jaxopt, imported on first use with its DeprecationWarning filtered."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import jaxopt
    return jaxopt


def jaxopt_minimize(kind, fun, grad_fn, x0, gtol, maxiter):
    """jaxopt's ``LBFGS`` (``kind="jaxopt-lbfgs"``) or ``NonlinearCG`` (``"jaxopt-ncg"``) on
    ``fun`` from ``x0``; ``(x, RelaxInfo)`` with the contract's max-norm convergence test."""
    jaxopt = import_jaxopt()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        if kind == "jaxopt-lbfgs":
            solver = jaxopt.LBFGS(fun=fun, maxiter=maxiter, tol=gtol, history_size=MEMORY)
        else:
            solver = jaxopt.NonlinearCG(fun=fun, maxiter=maxiter, tol=gtol)
        x, state = solver.run(x0)
    # jaxopt counts in int32; relax_info makes every solver's counters int64.
    return x, relax_info(state.iter_num, state.num_grad_eval + 1, inf_norm(grad_fn(x)), x, gtol)


def optax_minimize(fun, grad_fn, x0, gtol, maxiter):
    """``optax.lbfgs`` (zoom line search) on ``fun`` from ``x0``; ``(x, RelaxInfo)``."""
    import optax

    opt = optax.lbfgs(memory_size=MEMORY)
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
        return x, state, it + 1, nge + steps, inf_norm(g_next)

    state = opt.init(x0)
    carry = (x0, state, jnp.array(0), jnp.array(1), inf_norm(grad_fn(x0)))
    x, state, it, nge, _ = lax.while_loop(cond, body, carry)
    return x, relax_info(it, nge, inf_norm(grad_fn(x)), x, gtol)
