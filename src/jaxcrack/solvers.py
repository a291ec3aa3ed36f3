"""The solver registry: every relaxation solver behind one contract (:mod:`jaxcrack.contract`).

``REGISTRY[name](problem, x0, options) -> (x, RelaxInfo)`` for each name of
:data:`~jaxcrack.options.SOLVERS`:

- ``"lbfgs"``: plain L-BFGS (:mod:`jaxcrack.lbfgs`).
- ``"plbfgs"``: L-BFGS whose initial inverse Hessian is the exact inverse of the all-wet
  uniaxial-state Hessian at the current ``p`` (:mod:`jaxcrack.precond`: FFT in y,
  block-tridiagonal solve in x, ``O(N log N)``).
- ``"plbfgs-strip"``: the same with the operator homogenised over each strip from the per-cell
  Hessians of the warm start, so it follows a growing dry region; ``"plbfgs-restart"`` rebuilds
  that operator every 300 iterations.
- ``"auto-current"`` (the default, :data:`~jaxcrack.options.DEFAULT_SOLVER`): ``"auto"``
  whose first stage is L-BFGS preconditioned by the exact inverse of the current stiffness (the
  PSD-projected element Hessians of the warm start, :mod:`jaxcrack.blockchol`), see
  :func:`auto_current`.
- ``"newton"``: projected Newton with direct solves (``RelaxOptions.linear_solver``: the
  block-tridiagonal Cholesky in pure JAX, or SciPy's sparse LU on the host); ``"newton-tr"``:
  trust-region Newton-Krylov (:mod:`jaxcrack.newton`).
- ``"jaxopt-lbfgs"``, ``"jaxopt-ncg"``, ``"optax-lbfgs"``: library minimisers
  (:mod:`jaxcrack.adapters`).
- ``"auto"`` (the default until session 25): a composition of stages, descent first and
  Newton near the minimum (DESIGN.md section 3), built with :func:`fallback` -- see
  :func:`auto`.

A *stage* is ``stage(problem, x, options, previous) -> (x, RelaxInfo)``, where ``previous`` is
the :class:`RelaxInfo` of the stage before it (its budget may depend on it). Every solver reads
all its tunables from the :class:`~jaxcrack.options.RelaxOptions` it is given, so they are part
of the compile-cache key.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax.numpy as jnp
from jax import lax

from . import blockchol, precond
from .adapters import jaxopt_minimize, optax_minimize
from .contract import Problem, combine_info, inf_norm, relax_info
from .lbfgs import MEMORY, lbfgs_minimize
from .mechanics import free_to_full, volumetric_strain
from .newton import cell_free_dofs, element_hessians, projected_newton, trust_region_newton
from .options import SOLVERS, RelaxOptions

__all__ = [
    "REGISTRY",
    "AUTO_NEWTON_ITERATIONS",
    "RESTART_CHUNK",
    "KEEPS_CONVERGED_START",
    "preconditioner",
    "preconditioner_factor",
    "FirstStage",
    "first_stage",
    "descent_value_and_grad",
    "hess_blocks",
    "current_preconditioner",
    "fallback",
    "auto",
    "auto_current",
    "solve",
]

# Newton iterations of auto's second stage.
AUTO_NEWTON_ITERATIONS = 50
# Iterations between rebuilds of plbfgs-restart's strip operator.
RESTART_CHUNK = 300


def preconditioner_factor(lattice, p, params, x=None) -> precond.BlockFactor:
    """The factorised uniform-state operator at ``p``, or (given the state ``x``
    ``(2 N_free,)``) the strip-homogenised operator of its per-cell Hessians."""
    H = precond.uniform_gradient_hessian(lattice, p, params)
    if x is not None:
        Hc = precond.cell_gradient_hessians(lattice, free_to_full(lattice, x), params)
        H = precond.strip_average(lattice, Hc, H)
    return precond.factorize(lattice, H)


def preconditioner(lattice, p, params, x=None):
    """``q -> P^{-1} q`` for the operator of :func:`preconditioner_factor`."""
    factor = preconditioner_factor(lattice, p, params, x)
    return lambda q: precond.apply_inverse(lattice, factor, q)


def hess_blocks(lattice, params, window: float = 0.0):
    """``x -> (M, 6, 6)`` element Hessians of ``f~_e``, projected onto their PSD part (with
    ``window``, cells just past the band take their in-band block:
    :func:`jaxcrack.precond.cell_gradient_hessians`)."""

    def blocks(x):
        H_D = precond.cell_gradient_hessians(lattice, free_to_full(lattice, x), params, window)
        return element_hessians(lattice, H_D)

    return blocks


def descent_value_and_grad(pb: Problem, opts: RelaxOptions):
    """The ``value_and_grad_fn`` the L-BFGS stages pass (``None`` without the descent test)."""
    # With J~ beside the gradient, the L-BFGS line search also tests the energy decrease.
    return pb.value_and_grad_fn if opts.descent_line_search else None


def _plbfgs_stage(pb, x0, opts, maxiter, x_strip=None):
    return lbfgs_minimize(
        pb.grad_fn,
        x0,
        opts.gtol,
        maxiter,
        hinv=preconditioner(pb.lattice, pb.p, pb.params, x_strip),
        value_and_grad_fn=descent_value_and_grad(pb, opts),
        armijo_ftol=opts.armijo_ftol,
    )


def _lbfgs(pb, x0, opts):
    return lbfgs_minimize(
        pb.grad_fn,
        x0,
        opts.gtol,
        opts.iteration_cap,
        value_and_grad_fn=descent_value_and_grad(pb, opts),
        armijo_ftol=opts.armijo_ftol,
    )


def _plbfgs(pb, x0, opts):
    return _plbfgs_stage(pb, x0, opts, opts.iteration_cap)


def _plbfgs_strip(pb, x0, opts):
    return _plbfgs_stage(pb, x0, opts, opts.iteration_cap, x_strip=x0)


def current_preconditioner(pb: Problem, x, opts: RelaxOptions):
    """``q -> K(x)^{-1} q`` with ``K(x)`` the assembled element Hessians of the state ``x``,
    each projected onto its PSD part, plus ``opts.stiffness_ridge`` (:mod:`jaxcrack.blockchol`:
    exact, block-tridiagonal Cholesky, pure JAX)."""
    k = hess_blocks(pb.lattice, pb.params, opts.contact_window)(x)
    factor = blockchol.factorize(pb.lattice, k, opts.stiffness_ridge)
    return lambda q: blockchol.apply_inverse(pb.lattice, factor, q)


def _descent_round(pb, x, f, gn, opts, hinv, maxiter, crawl, start=None, memory=MEMORY):
    """One round of :func:`_current_descent`: L-BFGS from ``start`` (default ``x``) with the
    operator ``hinv``, judged against the kept state ``x`` (``J~ = f`` where ``crawl``,
    ``max|grad| = gn``); returns the state kept, its ``J~`` and ``max|grad|``, whether the
    round made progress, the round's info, and where the round ended with its ``J~``."""
    x2, info = lbfgs_minimize(
        pb.grad_fn,
        x if start is None else start,
        opts.gtol,
        maxiter,
        hinv=hinv,
        value_and_grad_fn=descent_value_and_grad(pb, opts),
        armijo_ftol=opts.armijo_ftol,
        crawl_limit=crawl,
        memory=memory,
    )
    progress = info.grad_norm < gn
    f2 = f
    if crawl:
        f2 = pb.fun(x2)
        progress = progress | (f2 < f)
    end = (x2, f2)
    x2 = jnp.where(progress, x2, x)
    f2 = jnp.where(progress, f2, f)
    gn2 = jnp.where(progress, info.grad_norm, gn) if crawl else jnp.minimum(info.grad_norm, gn)
    return x2, f2, gn2, progress, info, end


def _current_descent(
    pb, x0, opts, previous, maxiter, crawl=0, lowrank=0, patience=1, memory=MEMORY, every=0
):
    """L-BFGS whose initial inverse Hessian is the exact inverse of the current stiffness
    (DESIGN.md section 3: the operator that pays is the current one), built at the warm start
    and rebuilt at the state reached whenever the L-BFGS stalls (a failed line search from a
    fresh start) before ``gtol``; it stops when a rebuilt operator makes no progress or after
    ``maxiter`` iterations in all.

    ``crawl > 0`` (static) also rebuilds it after ``crawl`` consecutive steps shorter than
    :data:`~jaxcrack.lbfgs.CRAWL_STEP` of the quasi-Newton step. Late in a run, cells that
    were outside the band of g at the warm start (zero stiffness, so only the ridge in the
    operator) enter it during the relaxation; the operator then sends directions of size 1-50
    along them and every line search cuts the step to 1e-8-1e-6 (80x80, Fig. 2 parameters,
    dry fraction 0.18: 1000 iterations without converging). A round that ends so counts as
    progress where it lowered J~ (every step is a descent step), since max|grad| need not
    fall while crawling.

    ``lowrank > 0`` (static) keeps the factorisation where only such cells changed: each cell
    that has entered the band since the factorisation adds its element block now (rank <= 3)
    as rank-one terms, inverted by the Woodbury identity (:class:`jaxcrack.blockchol.Corrected`,
    ``lowrank`` slots; one batched solve per rebuild instead of a factorisation), and the
    operator is refactored only where no such cell entered, too many did, or the slots are
    full (:func:`_refresh_lowrank`).

    ``patience > 1`` (static) stops only after that many consecutive rounds without progress
    and starts each round where the last one ended; the state returned is the last one that
    made progress. Late in a run J~ changes by less than its rounding over a crawling round
    (80x80, Fig. 2 parameters, flip 3952: the last round moved ``u`` and left J~ equal to 16
    digits), so one such round is not evidence of a minimum.

    ``memory`` (static): the L-BFGS curvature pairs kept within a round.

    ``every > 0`` (static) ends each round after at most ``every`` iterations, so the operator
    is rebuilt at least that often (:attr:`~jaxcrack.options.RelaxOptions.refresh_every`)."""
    lat = pb.lattice
    if lowrank:
        k0 = hess_blocks(lat, pb.params, opts.contact_window)(x0)
        f = blockchol.factorize(lat, k0, opts.stiffness_ridge)
        corr = blockchol.corrected(f, x0.shape[0], lowrank)
        state0 = (corr, k0, _band_region(pb, x0), jnp.zeros(lat.cells.shape[0], bool))
    else:
        state0 = ()

    def operator(x, state):
        if lowrank:
            return lambda q: blockchol.apply_corrected(lat, state[0], q)
        return current_preconditioner(pb, x, opts)

    def cond(c):
        x, f, it, nge, gn, stale, _, _ = c
        return (gn > opts.gtol) & jnp.isfinite(gn) & (it < maxiter) & (stale < patience)

    def body(c):
        x, f, it, nge, gn, stale, state, cur = c
        # With patience, the rounds go on from where the last one ended (``cur``), which may
        # be past the kept state: a round that lowers neither max|grad| nor J~ measurably is
        # not yet a reason to stop.
        start = cur[0] if patience > 1 else None
        hinv = operator(x if start is None else start, state)
        budget = maxiter - it
        if every:
            budget = jnp.minimum(budget, every)
        x2, f2, gn2, progress, info, end = _descent_round(
            pb, x, f, gn, opts, hinv, budget, crawl, start, memory
        )
        cur = end if patience > 1 else ()
        it2 = it + info.iterations
        stale = jnp.where(progress, 0, stale + 1)
        if lowrank:
            # The next round's operator, at the state it starts from (not built after the last).
            more = (gn2 > opts.gtol) & (it2 < maxiter) & (stale < patience)
            at = end[0] if patience > 1 else x2
            state = lax.cond(more, lambda s: _refresh_lowrank(pb, at, opts, s), lambda s: s, state)
        return x2, f2, it2, nge + info.grad_evals + value_evals, gn2, stale, state, cur

    # With crawl, each round's progress test evaluates J~ once more (counted as an evaluation),
    # and the rounds need J~ at the start, which a start already at gtol does not: it costs
    # one gradient, as in every solver of KEEPS_CONVERGED_START.
    value_evals = 1 if crawl else 0
    gn0 = inf_norm(pb.grad_fn(x0))
    zero = jnp.zeros((), x0.dtype)
    if crawl:
        descends = gn0 > opts.gtol
        f0 = lax.cond(descends, pb.fun, lambda x: zero, x0)
        nge0 = 1 + descends.astype(jnp.int64)
    else:
        f0, nge0 = zero, jnp.array(1)
    c = (x0, f0, jnp.array(0), nge0, gn0)
    cur0 = (x0, f0) if patience > 1 else ()
    x, _, it, nge, gn, _, _, _ = lax.while_loop(cond, body, c + (jnp.array(0), state0, cur0))
    return x, relax_info(it, nge, gn, x, opts.gtol)


# Cells corrected per refresh (static batch; more changed cells mean a refactorisation), and
# rank-one terms per cell (the PSD element blocks of this energy have rank <= 3: the rigid
# motions are their null space).
LOWRANK_BATCH = 8
LOWRANK_TERMS = 3


def _band_region(pb, x):
    """Per cell ``(M,)``: 0 compressed past the band of g (``b tr U < -1``), 1 inside it, 2
    expanded past it (zero elastic energy)."""
    s = pb.params.b * volumetric_strain(pb.lattice, free_to_full(pb.lattice, x))
    return jnp.where(s < -1.0, 0, jnp.where(s > 1.0, 2, 1)).astype(jnp.int32)


def _refresh_lowrank(pb, x, opts, state):
    """The operator for the next round at ``x``. ``state = (Corrected, element blocks and
    regions at the factorisation, corrected-cell mask)``: where 1 to :data:`LOWRANK_BATCH`
    cells that were expanded past the band of g at the factorisation (zero blocks there) have
    re-entered it, and the slots hold them, each adds the difference of its element block now
    and then (its :data:`LOWRANK_TERMS` largest eigenpairs) as signed rank-one corrections;
    otherwise the operator is refactored at ``x``."""
    corr, k0, r0, done = state
    lat = pb.lattice
    R, n = corr.W.shape
    k = hess_blocks(lat, pb.params, opts.contact_window)(x)
    r = _band_region(pb, x)
    # Only cells that were expanded past the band at the factorisation (zero blocks in K0) and
    # have re-entered it: the others' blocks change smoothly, and L-BFGS follows them.
    changed = (r0 == 2) & (r != 2) & ~done
    n_new = jnp.sum(changed)
    fits = (n_new > 0) & (n_new <= LOWRANK_BATCH) & (corr.used + LOWRANK_TERMS * n_new <= R)

    def add(_):
        cells = jnp.argsort(~changed, stable=True)[:LOWRANK_BATCH]
        lam, vec = jnp.linalg.eigh(k[cells] - k0[cells])
        top = jnp.argsort(-jnp.abs(lam), axis=-1)[:, :LOWRANK_TERMS]
        lam = jnp.take_along_axis(lam, top, axis=-1)
        vec = jnp.take_along_axis(vec, top[:, None, :], axis=-1)
        u = jnp.sqrt(jnp.abs(lam))[:, None, :] * vec  # (B, 6, T)
        u = jnp.swapaxes(u, 1, 2).reshape(-1, 6)
        dofs = jnp.repeat(jnp.asarray(cell_free_dofs(lat))[cells], LOWRANK_TERMS, axis=0)
        u = jnp.where(dofs >= 0, u, 0.0)
        dofs = jnp.where(dofs >= 0, dofs, n).astype(jnp.int32)
        active = jnp.repeat(changed[cells], LOWRANK_TERMS) & (lam.reshape(-1) != 0)
        c2 = blockchol.add_corrections(lat, corr, u, dofs, jnp.sign(lam).reshape(-1), active)
        return c2, k0, r0, done | changed

    def refactor(_):
        f = blockchol.factorize(lat, k, opts.stiffness_ridge)
        return blockchol.corrected(f, n, R), k, r, jnp.zeros_like(done)

    return lax.cond(fits, add, refactor, None)


def _plbfgs_restart(pb, x0, opts):
    """Strip-homogenised preconditioned L-BFGS, rebuilt from the current state every
    :data:`RESTART_CHUNK` iterations (the memory is dropped at each rebuild)."""
    maxiter = opts.iteration_cap

    def cond(c):
        x, it, nge, gn = c
        return (gn > opts.gtol) & jnp.isfinite(gn) & (it < maxiter)

    def body(c):
        x, it, nge, gn = c
        x, info = _plbfgs_stage(pb, x, opts, jnp.minimum(RESTART_CHUNK, maxiter - it), x_strip=x)
        return x, it + info.iterations, nge + info.grad_evals, info.grad_norm

    c = (x0, jnp.array(0), jnp.array(1), inf_norm(pb.grad_fn(x0)))
    x, it, nge, gn = lax.while_loop(cond, body, c)
    return x, relax_info(it, nge, gn, x, opts.gtol)


def _blockchol_solve(lattice, factor_ridge):
    # The block Thomas elimination forms explicit Schur-complement inverses; with a ridge of
    # 1e-10 (SuperLU's) one of them can lose definiteness in rounding (NaN directions, measured
    # at 16x16, K = 1e5). So the factorisation takes stiffness_ridge (1e-8), and CG steps
    # preconditioned by it solve SuperLU's system: with the factorisation alone, its bias on
    # soft modes left 2 of 298 relaxations at max|grad| ~1e-7 (32x32 IP-like, docs/benchmarks.md).
    def solve(k, g, ridge):
        return blockchol.refined_solve(lattice, k, g, ridge, factor_ridge)

    return solve


def _newton_stage(pb, x0, opts, maxiter):
    lat = pb.lattice
    x, it, nge, gn = projected_newton(
        pb.grad_fn,
        hess_blocks(lat, pb.params),
        lat,
        x0,
        opts.gtol,
        maxiter,
        linear_solve=(
            _blockchol_solve(lat, opts.stiffness_ridge)
            if opts.linear_solver == "blockchol"
            else None
        ),
    )
    return x, relax_info(it, nge, gn, x, opts.gtol)


def _newton(pb, x0, opts):
    return _newton_stage(pb, x0, opts, opts.iteration_cap)


def _newton_tr(pb, x0, opts):
    hinv = preconditioner(pb.lattice, pb.p, pb.params)
    x, it, nge, gn = trust_region_newton(pb.grad_fn, x0, opts.gtol, opts.iteration_cap, hinv)
    return x, relax_info(it, nge, gn, x, opts.gtol)


def _jaxopt(kind):
    def run(pb, x0, opts):
        return jaxopt_minimize(kind, pb.fun, pb.grad_fn, x0, opts.gtol, opts.iteration_cap)

    return run


def _optax(pb, x0, opts):
    return optax_minimize(pb.fun, pb.grad_fn, x0, opts.gtol, opts.iteration_cap)


def fallback(first, then):
    """The stage that runs ``first`` and, if it did not converge, ``then`` from its state.

    Where neither converges, the state with the smaller ``max|grad|`` is kept (every stage
    descends, so either is below the warm start); the info is :func:`combine_info`.
    """

    def stage(pb, x0, opts, previous=None):
        x, info = first(pb, x0, opts, previous)

        def more(x):
            x2, info2 = then(pb, x, opts, info)
            return jnp.where(info2.grad_norm < info.grad_norm, x2, x), combine_info(info, info2)

        return lax.cond(info.converged, lambda x: (x, info), more, x)

    return stage


def _auto_descent(pb, x0, opts, previous):
    return _plbfgs_stage(pb, x0, opts, min(opts.auto_switch, opts.iteration_cap))


def _auto_newton(pb, x0, opts, previous):
    return _newton_stage(pb, x0, opts, AUTO_NEWTON_ITERATIONS)


def _rest_of_budget(opts, previous):
    # The iterations left after the descent stage and the stages before this one (previous is
    # their combined info).
    return jnp.maximum(opts.iteration_cap - opts.auto_switch - previous.iterations, 1)


def _auto_rescue(pb, x0, opts, previous):
    """Where Newton stalled: L-BFGS preconditioned by the current stiffness (rebuilt where it
    stalls) for up to ``auto_switch`` iterations of what is left of the budget.

    Stage 1 has already failed with the uniform operator, and late in a run, with a large dry
    region, that operator is a poor one: on event 508 of the IP-like 32x32 run (dry fraction
    0.26, docs/benchmarks.md "Whole runs, one core") ``auto`` with the uniform continuation
    as its last stage ended at max|grad| 3.5e-8 after 20000 iterations; with this stage before
    it, it converges after 1056 (2689 evaluations). The uniform continuation stays as the last
    resort (the shear-band events of S3 converged with it)."""
    return _current_descent(
        pb, x0, opts, previous, jnp.minimum(opts.auto_switch, _rest_of_budget(opts, previous))
    )


def _auto_continue(pb, x0, opts, previous):
    return _plbfgs_stage(pb, x0, opts, _rest_of_budget(opts, previous))


def _auto_current_continue(pb, x0, opts, previous):
    """``auto-current``'s last stage: its own first stage (the current stiffness, rebuilt
    where the L-BFGS stalls or crawls) for the rest of the budget, where ``auto`` goes on with
    the uniform operator. Late in a run that operator is a poor one: on event 2387 of the 80x80
    Fig. 2 run (dry fraction 0.19) the uniform continuation ended at max|grad| 1.9e-5 after
    the whole 20000-iteration budget, and this stage converged after 2911 iterations in all.
    It stops after ``opts.crawl_patience`` failed rounds in a row (nothing comes after it)."""
    return _current_descent(
        pb,
        x0,
        opts,
        previous,
        _rest_of_budget(opts, previous),
        opts.crawl_refresh,
        opts.crawl_lowrank,
        opts.crawl_patience,
        opts.current_memory,
        opts.refresh_every,
    )


_NEWTON_THEN_RESCUE = fallback(_auto_newton, _auto_rescue)
_AUTO_REST = fallback(_NEWTON_THEN_RESCUE, _auto_continue)
_AUTO = fallback(_auto_descent, _AUTO_REST)


def _auto_current_descent(pb, x0, opts, previous):
    return _current_descent(
        pb,
        x0,
        opts,
        previous,
        min(opts.auto_switch, opts.iteration_cap),
        opts.crawl_refresh,
        opts.crawl_lowrank,
        memory=opts.current_memory,
        every=opts.refresh_every,
    )


_AUTO_CURRENT = fallback(
    _auto_current_descent, fallback(_NEWTON_THEN_RESCUE, _auto_current_continue)
)


def auto(pb: Problem, x0, opts: RelaxOptions):
    """The default, descent first and Newton near the minimum (DESIGN.md section 3):

    1. L-BFGS preconditioned by the uniform-state operator, up to ``opts.auto_switch``
       iterations (this alone converges every event of the crack-like and IP-like regimes
       measured);
    2. if not converged (the shear-band regime), projected Newton with direct solves
       (``opts.linear_solver``) from the descended state, up to 50 iterations;
    3. if Newton stalls, L-BFGS preconditioned by the current stiffness from Newton's state
       for up to ``opts.auto_switch`` iterations, and if that fails too the L-BFGS of stage 1
       for the rest of the ``maxiter`` budget (:func:`_auto_rescue`, then :func:`_auto_continue`).

    Measured on the first S3 event at 40x40 (K = G = 1e3, docs/benchmarks.md): the minimum has
    about 150 wet shear-band cells with ``b tr U`` between 0.9 and 1, within ``1e-6`` in tr U of
    the edge of the C1 band of g, where the curvature of ``f~_e`` in tr U jumps from about
    ``5e5`` to 0. Newton's quadratic model holds only inside that sliver, so stage 2 (and
    newton-tr) stalls there; at 24x24 stage 2 converges after stage 1. Stage 3 was
    strip-preconditioned restarts, which drop the L-BFGS memory every 300 iterations; on that
    event they ended at max|grad| 8.4e-9 after 21009 iterations, the continuation converged
    after 15924.
    """
    if opts.iteration_cap <= opts.auto_switch:
        return _auto_descent(pb, x0, opts, None)
    return _AUTO(pb, x0, opts)


def auto_current(pb: Problem, x0, opts: RelaxOptions):
    """:func:`auto` with the current stiffness in its first stage: L-BFGS preconditioned by
    the exact inverse of the PSD-projected stiffness of the warm start (rebuilt where it
    stalls or crawls, :mod:`jaxcrack.blockchol`) for up to ``opts.auto_switch`` iterations,
    then, if not converged, ``auto``'s projected Newton and current-stiffness rescue, and last
    the first stage again for the rest of the budget (:func:`_auto_current_continue`)."""
    if opts.iteration_cap <= opts.auto_switch:
        return _auto_current_descent(pb, x0, opts, None)
    return _AUTO_CURRENT(pb, x0, opts)


REGISTRY = {
    "auto": auto,
    "plbfgs": _plbfgs,
    "newton": _newton,
    "newton-tr": _newton_tr,
    "plbfgs-strip": _plbfgs_strip,
    "plbfgs-restart": _plbfgs_restart,
    "auto-current": auto_current,
    "lbfgs": _lbfgs,
    "jaxopt-lbfgs": _jaxopt("jaxopt-lbfgs"),
    "jaxopt-ncg": _jaxopt("jaxopt-ncg"),
    "optax-lbfgs": _optax,
}
assert tuple(REGISTRY) == SOLVERS, "the registry and options.SOLVERS must list the same names"


# The solvers that return the warm start unchanged (0 iterations) when it already satisfies
# gtol; jaxopt's loops test their own l2 criterion and may still take steps. For these, the
# driver's skipping of the start relaxation at an equilibrium (invasion.Runner) is bitwise what
# relaxing would give; tests/test_solver_contract.py checks the property for every name.
KEEPS_CONVERGED_START = frozenset(SOLVERS) - {"jaxopt-lbfgs", "jaxopt-ncg"}


class FirstStage(NamedTuple):
    """A solver split into an L-BFGS first stage and the stages after it (see
    :func:`first_stage`).

    preconditioner: ``None`` (plain L-BFGS), ``"uniform"`` (the uniform-state operator at
    ``p``) or ``"strip"`` (strip-homogenised at the warm start); maxiter: the stage's
    iteration cap; rest: ``stage(problem, x, options, previous) -> (x, RelaxInfo)`` run where
    the first stage did not converge (composed as :func:`fallback` does), or ``None``.
    """

    preconditioner: str | None
    maxiter: int
    rest: Callable | None


def first_stage(opts: RelaxOptions) -> FirstStage | None:
    """How ``opts.solver`` splits into an L-BFGS stage (:func:`jaxcrack.lbfgs.lbfgs_minimize`
    with the value-and-gradient of :attr:`~jaxcrack.options.RelaxOptions.descent_line_search`)
    and what follows it, so that a caller can run the first stage one iteration at a time
    (the per-lane machine of :mod:`jaxcrack.machine`); ``None`` for a solver without one.
    Running the returned stages gives the solver's own result."""
    cap = opts.iteration_cap
    if opts.solver == "lbfgs":
        return FirstStage(None, cap, None)
    if opts.solver == "plbfgs":
        return FirstStage("uniform", cap, None)
    if opts.solver == "plbfgs-strip":
        return FirstStage("strip", cap, None)
    if opts.solver == "auto":
        if cap <= opts.auto_switch:
            return FirstStage("uniform", cap, None)
        return FirstStage("uniform", opts.auto_switch, _AUTO_REST)
    return None


def solve(pb: Problem, x0, opts: RelaxOptions) -> tuple:
    """Relax ``pb`` from ``x0`` with the solver ``opts.solver``: ``(x, RelaxInfo)``."""
    return REGISTRY[opts.solver](pb, x0, opts)
