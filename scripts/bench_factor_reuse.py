"""Would reusing the current-stiffness factorisation across relaxations pay? (issue 11)

The stiffness of ``J~`` does not depend on ``p`` or ``phi`` (both enter ``J~`` linearly in
``tr U``; eq. J:elastic:scaled), so the factorisation that ``auto-current`` builds at the warm
start of one relaxation is a candidate preconditioner for the next one, whose warm start is
close by. This script measures, for each case of ``bench_late.py`` (32x32, seed 0, to
``--dry``):

1. **Where a whole ``auto-current`` run's time goes** (one ``Runner``, step by step): the wall
   time of each step, the gradient evaluations and iterations of its relaxations, its
   block-Cholesky factorisations and its host (SuperLU) Newton solves, counted by host
   callbacks, and the unit costs of ``bench_late.factor_cost``, so that the steps' wall time
   splits into evaluations, block solves (one per iteration) and factorisations.
2. **Fresh against stale first rounds**, teacher-forced on that run's flips: every relaxation
   of the run (each pressure step, then the flip) is repeated from its warm start with the
   first round of ``auto-current``'s current-stiffness L-BFGS twice, once with the factor
   built at its own warm start (what ``auto-current`` does) and once with the factor built at
   the previous relaxation's warm start (reuse). The trajectory itself is the full
   ``auto-current`` relaxation, and at each event the run's flip must be the candidate of the
   replayed state (``candidates_ok``).

A relaxation's cost is counted in gradient equivalents: evaluations + iterations x (one solve)
+ (one factorisation where fresh and the warm start does not already meet gtol). ``oracle``
takes the cheaper of the two per relaxation, an upper bound on what any refresh rule could
save.

    python scripts/bench_factor_reuse.py --cases fig2,ip --out docs/benchmarks/factor_reuse.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from jaxcrack._checks import setup_process

setup_process()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import blockchol, solvers  # noqa: E402
from jaxcrack.contract import inf_norm  # noqa: E402
from jaxcrack.flip_rule import most_unstable  # noqa: E402
from jaxcrack.mechanics import free_to_full, full_to_free  # noqa: E402
from jaxcrack.relaxation import problem  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_late import CASES, COUNTS, counting, factor_cost, runner_for  # noqa: E402  (the harness's)


def profile_run(lat, gamma, prm, ro, dry):
    """One ``auto-current`` run step by step: per-step wall, counters and the events."""
    undo = counting()
    try:
        runner = runner_for(lat, gamma, prm, ro, stop_dry_fraction=dry)
        start = runner.state
        steps = []
        t0 = time.perf_counter()
        while not runner.finished:
            t, c0 = time.perf_counter(), dict(COUNTS)
            if runner.step():
                steps.append(
                    dict(
                        wall_s=time.perf_counter() - t,
                        **{k: COUNTS[k] - c0[k] for k in COUNTS},
                    )
                )
        wall = time.perf_counter() - t0
    finally:
        undo()
    return start, steps, wall, runner.results()[0]


def replay(lat, gamma, prm, ro, start, res):
    """Teacher-forced fresh and stale first rounds of every relaxation of the run ``res``."""

    @jax.jit
    def factor_at(x):
        return blockchol.factorize(lat, solvers.hess_blocks(lat, prm)(x), ro.stiffness_ridge)

    @jax.jit
    def first_round(x0, phi, p, factor):
        pb = problem(lat, phi, p, prm)
        f0, gn0 = pb.fun(x0), inf_norm(pb.grad_fn(x0))
        _, _, gn, _, info, _ = solvers._descent_round(
            pb,
            x0,
            f0,
            gn0,
            ro,
            lambda q: blockchol.apply_inverse(lat, factor, q),
            ro.auto_switch,
            ro.crawl_refresh,
        )
        return info.iterations, info.grad_evals, gn

    @jax.jit
    def full(x0, phi, p):
        return solvers.solve(problem(lat, phi, p, prm), x0, ro)

    @jax.jit
    def candidate(u, phi, p):
        return most_unstable(lat, u, phi, p, gamma)

    rows, previous = [], None
    u, phi, k = jnp.asarray(start.u), jnp.asarray(start.phi), int(start.p_index)
    dp = float(prm.dp)

    def relax(event, kind, u0, phi_r, p):
        nonlocal previous
        x0 = full_to_free(lat, u0)
        fresh = factor_at(x0)
        a = first_round(x0, phi_r, p, fresh)
        b = a if previous is None else first_round(x0, phi_r, p, previous)
        previous = fresh
        x, info = full(x0, phi_r, p)
        rows.append(
            dict(
                event=event,
                kind=kind,
                fresh_iterations=int(a[0]),
                fresh_evals=int(a[1]),
                fresh_converged=bool(a[2] <= ro.gtol),
                stale_iterations=int(b[0]),
                stale_evals=int(b[1]),
                stale_converged=bool(b[2] <= ro.gtol),
                iterations=int(info.iterations),
                evals=int(info.grad_evals),
                converged=bool(info.converged),
            )
        )
        return free_to_full(lat, x)

    ok = 0
    for e, (ke, cell) in enumerate(zip(res.events.p_index, res.events.cell, strict=True)):
        while k < ke:
            u = relax(
                e, "p_step", u * (((k + 1) * dp) / (k * dp)) ** (1 / prm.nu), phi, (k + 1) * dp
            )
            k += 1
        any_u, c, _ = candidate(u, phi, k * dp)
        ok += bool(any_u) and int(c) == int(cell)
        phi = phi.at[int(cell)].set(1.0 - phi[int(cell)])
        u = relax(e, "flip", u, phi, k * dp)
    return rows, ok


def summarize(rows, steps, unit, res, ok):
    # Both at their in-loop time, as the evaluations: session 16 used the dispatched ratios
    # (factorisation 35-43 evaluations), which put a factorisation at half its cost inside
    # the compiled step (58-84) and made reuse look like a wash.
    g_us = unit["value_and_grad_in_loop_us"]
    fac, solve = unit["factorize_in_loop_us"] / g_us, unit["solve_in_loop_us"] / g_us
    a = {k: np.array([r[k] for r in rows]) for k in rows[0] if k != "kind"}
    # A relaxation whose warm start already meets gtol builds no factorisation.
    iterates = a["fresh_iterations"] > 0
    fresh = a["fresh_evals"] + solve * a["fresh_iterations"] + fac * iterates
    stale = a["stale_evals"] + solve * a["stale_iterations"]
    g = unit["value_and_grad_in_loop_us"] * 1e-6
    replayed = [(r["iterations"], r["evals"]) for r in rows if r["kind"] == "flip"]
    run = list(zip(res.events.iterations.tolist(), res.events.grad_evals.tolist(), strict=True))
    same = np.array([mine == theirs for mine, theirs in zip(replayed, run, strict=True)])
    w = np.array([s["wall_s"] for s in steps[1:]])  # the first step compiles
    return dict(
        relaxations=len(rows),
        relaxations_that_iterate=int(iterates.sum()),
        events=res.n_events,
        candidates_ok=ok,
        # The replay repeats the run's relaxations (iteration and evaluation counts) until
        # rounding first differs: the jitted relaxation alone is not fused as inside the step,
        # and the minima are degenerate where vertices touch only expanded dry cells.
        flips_equal_to_run=int(np.sum(same)),
        first_flip_differing=int(np.argmin(same)) if not same.all() else None,
        steps_wall_s_without_first=float(w.sum()),
        factorisations=int(sum(s["factorisations"] for s in steps)),
        host_newton_solves=int(sum(s["host_solves"] for s in steps)),
        evals_in_loop_s=float(a["evals"].sum() * g),
        first_round=dict(
            fresh_iterations=int(a["fresh_iterations"].sum()),
            stale_iterations=int(a["stale_iterations"].sum()),
            fresh_evals=int(a["fresh_evals"].sum()),
            stale_evals=int(a["stale_evals"].sum()),
            fresh_converged=int(a["fresh_converged"].sum()),
            stale_converged=int(a["stale_converged"].sum()),
            fresh_cost_grads=float(fresh.sum()),
            stale_cost_grads=float(stale.sum()),
            oracle_cost_grads=float(np.minimum(fresh, stale).sum()),
            whole_relaxations_cost_grads=float(
                a["evals"].sum()
                + solve * a["iterations"].sum()
                + fac * sum(s["factorisations"] for s in steps)
            ),
        ),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default="fig2,ip")
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--dry", type=float, default=0.3)
    ap.add_argument("--out", default="docs/benchmarks/factor_reuse.json")
    args = ap.parse_args(argv)
    out = {}
    for case in args.cases.split(","):
        lat = jc.TriangularLattice(args.n, args.n)
        prm = jc.Params(**CASES[case])
        gamma = jc.random_gamma(0, lat, prm.dgamma)
        ro = jc.RelaxOptions("auto-current")
        start, steps, wall, res = profile_run(lat, gamma, prm, ro, args.dry)
        unit = factor_cost(args.n, case)
        rows, ok = replay(lat, gamma, prm, ro, start, res)
        out[case] = dict(
            wall_s=wall,
            unit_costs=unit,
            summary=summarize(rows, steps, unit, res, ok),
            steps=steps,
            run_iterations=res.events.iterations.tolist(),
            run_grad_evals=res.events.grad_evals.tolist(),
            relaxations=rows,
        )
        print(case, json.dumps(out[case]["summary"], indent=1), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
