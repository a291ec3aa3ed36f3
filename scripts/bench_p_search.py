"""The pressure search between events: stepping one grid pressure at a time against the
bisecting search (``p_search="bisect"``), whole runs side by side in one process (issue 11).

For each case (IP-like and the Fig. 2 parameters, seed 0) and grid (``dp = dgamma/500`` the
default, and ``dgamma/5000`` a fine one), one ``jaxcrack.simulate`` run per search to
``--events`` flips, after a one-event warm-up of each (so the wall times exclude compiling).
Reported: whether the flips (cell, dry, p_index) are identical, the largest margin difference,
the pressure-step relaxations and their gradient evaluations, the evaluations of the
relaxations after flips, and wall times. The JSON goes to ``--out``.

    python scripts/bench_p_search.py                     # 16x16, 100 events
    python scripts/bench_p_search.py --n 32 --events 300
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402

CASES = {"ip": (1e4, 1e3, 1e-2), "fig2": (1e5, 2e4, 1e-3)}


def compare(case, n, events, fine, seed=0, solver="auto"):
    K, G, dg = CASES[case]
    lat = jc.TriangularLattice(n, n)
    prm = jc.Params(K=K, G=G, dgamma=dg, dp=dg / 500 / fine)
    gamma = jc.random_gamma(seed, lat, dg)
    for s in jc.P_SEARCHES:  # compile both first
        jc.simulate(lat, gamma, prm, max_events=1, p_search=s, solver=solver, progress=False)
    runs, wall = {}, {}
    for s in jc.P_SEARCHES:
        t = time.perf_counter()
        runs[s] = jc.simulate(
            lat, gamma, prm, max_events=events, p_search=s, solver=solver, progress=False
        )
        wall[s] = time.perf_counter() - t
    a, b = runs["step"].events, runs["bisect"].events
    same = all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("cell", "dry", "p_index"))
    out = dict(
        case=case, n=n, dp=float(prm.dp), dp_over_dgamma=float(prm.dp) / dg, events=events,
        same_flips=bool(same), margin_max_diff=float(np.max(np.abs(a.margin - b.margin))),
    )  # fmt: skip
    for s, e in (("step", a), ("bisect", b)):
        out[s] = dict(
            p_step_relaxations=int(e.p_steps.sum()),
            p_step_grad_evals=int(e.p_step_grad_evals.sum()),
            flip_grad_evals=int(e.grad_evals.sum()),
            wall_s=round(wall[s], 2),
            all_converged=bool(runs[s].all_converged),
        )
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--events", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("docs/benchmarks/p_search.json"))
    a = ap.parse_args(argv)
    rows = []
    print("case  dp/dgamma  same  p-step relax (step/bisect)  p-step evals  flip evals  wall s")
    for case in CASES:
        for fine in (1, 10):
            r = compare(case, a.n, a.events, fine)
            rows.append(r)
            st, bi = r["step"], r["bisect"]
            print(
                f"{case:5s} {r['dp_over_dgamma']:.0e}  {r['same_flips']!s:5s} "
                f"{st['p_step_relaxations']:6d} / {bi['p_step_relaxations']:<6d} "
                f"{st['p_step_grad_evals']:7d} / {bi['p_step_grad_evals']:<7d} "
                f"{st['flip_grad_evals']:6d} / {bi['flip_grad_evals']:<6d} "
                f"{st['wall_s']:.1f} / {bi['wall_s']:.1f}",
                flush=True,
            )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(jax=jax.__version__, backend=jax.default_backend(), date=time.strftime("%F"))
    a.out.write_text(json.dumps(dict(meta=meta, runs=rows), indent=1) + "\n")
    print("wrote", a.out)


if __name__ == "__main__":
    main()
