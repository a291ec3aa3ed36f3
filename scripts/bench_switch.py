"""Where ``auto`` hands over to Newton (``RelaxOptions.auto_switch``) and which linear solver
Newton uses (``linear_solver``): whole runs, late-stage cost and flips (issue 11).

One ``jaxcrack.Runner`` run per switch value, one after another in this process, to
``--dry`` (seed 0). Reported per run: events, wall time, gradient evaluations of the flip and
pressure-step relaxations, the median per flip at dry fraction >= 0.05, the flips whose
relaxation reached Newton, non-converged events, and the first event where the flips
(cell, p_index) part from the first switch value listed. Factorisations are not in the
evaluation counts (docs/benchmarks.md, "Newton direction", has their cost).

    python scripts/bench_switch.py --linear-solver superlu --switch 1000 100
    python scripts/bench_switch.py --case fig2 --dry 0.3 --linear-solver blockchol
"""

from __future__ import annotations

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402

CASES = {"ip": (1e4, 1e3, 1e-2), "fig2": (1e5, 2e4, 1e-3)}


def run(lat, gamma, prm, dry, switch, linear_solver):
    ro = jc.RelaxOptions("auto", auto_switch=switch, linear_solver=linear_solver)
    r = jc.Runner(lat, gamma, prm, options=jc.RunOptions(stop_dry_fraction=dry), relax_options=ro)
    t = time.perf_counter()
    while not r.finished:
        r.step()
    wall = time.perf_counter() - t
    res = r.results()[0]
    e = res.events
    late = res.observables.dry_fraction >= 0.05
    row = dict(
        auto_switch=switch, linear_solver=linear_solver, events=res.n_events,
        wall_s=round(wall, 1), flip_grad_evals=int(e.grad_evals.sum()),
        p_step_grad_evals=int(e.p_step_grad_evals.sum()),
        median_late=float(np.median(e.grad_evals[late])) if late.any() else None,
        flips_reaching_newton=int(np.sum(e.iterations > switch)),
        nonconverged=int((~e.converged).sum()),
    )  # fmt: skip
    return row, e


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--dry", type=float, default=0.15)
    ap.add_argument("--case", default="ip", choices=sorted(CASES))
    ap.add_argument("--linear-solver", default="superlu", choices=jc.LINEAR_SOLVERS)
    ap.add_argument("--switch", type=int, nargs="+", default=[1000, 100])
    a = ap.parse_args(argv)
    K, G, dg = CASES[a.case]
    lat = jc.TriangularLattice(a.n, a.n)
    prm = jc.Params(K, G, dg)
    gamma = jc.random_gamma(0, lat, dg)
    ref = None
    for sw in a.switch:
        row, e = run(lat, gamma, prm, a.dry, sw, a.linear_solver)
        if ref is None:
            ref = e
        else:
            m = min(len(ref.cell), len(e.cell))
            part = np.nonzero((ref.cell[:m] != e.cell[:m]) | (ref.p_index[:m] != e.p_index[:m]))
            row["first_parting_event"] = int(part[0][0]) if len(part[0]) else None
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
