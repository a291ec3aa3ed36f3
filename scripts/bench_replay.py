"""Replay the flips of a run with other relaxation options: the relaxation cost on the same flips.

Free runs with two solvers part once a relaxation reaches another local minimum, and from then
on their costs compare trajectories, not solvers (docs/benchmarks.md, "Refreshing the current
stiffness when L-BFGS crawls": two 80x80 runs cost 89,931 against 236,813 evaluations before
they parted, and 426,112 against 293,901 after). This harness holds the flips fixed: from a
checkpoint of a run directory it imposes the run's own flips (cell, new value, grid pressure)
one after another and relaxes with ``jaxcrack.relax`` for each spec (a solver name with
optional ``:field=value`` pairs of :class:`jaxcrack.RelaxOptions`, as in
``scripts/bench_late.py``). Where the grid pressure rose before a flip, every grid pressure in
between is relaxed from the scaled state, as the stepping search of ``jaxcrack.step.advance``
does, so with the run's own options the replay repeats the run's relaxations.

Reported per spec: wall time (the first relaxation, which compiles, apart), evaluations,
median evaluations per flip, unconverged relaxations, and per event (event, wall s,
iterations, evaluations, max|grad|, converged). Each spec runs in this process one after
another; run it pinned to one core.

    python scripts/bench_replay.py RUNDIR --start 2281 --stop 2341 \\
        --solvers auto-current:crawl_refresh=0 auto-current --out replay.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack.checkpoints import list_checkpoints, read_checkpoint  # noqa: E402
from jaxcrack.rundir import lattice_from, params_from, read_manifest  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_late import relax_options  # noqa: E402  (the spec parser of the whole-run harness)


def checkpoint_at(run: Path, n_events: int | None) -> dict:
    """The checkpoint after exactly ``n_events`` events (``None``: the newest)."""
    found = dict(list_checkpoints(run))
    if not found:
        raise SystemExit(f"{run}: no checkpoint")
    n = max(found) if n_events is None else n_events
    if n not in found:
        raise SystemExit(f"{run}: no checkpoint after {n} events (there are {sorted(found)})")
    return read_checkpoint(found[n], read_manifest(run))


def replay(run: Path, spec: str, start: dict, flips: dict, stop: int) -> dict:
    m = read_manifest(run)
    lat, prm = lattice_from(m), params_from(m)
    ro = relax_options(spec)
    u, phi, k = jnp.asarray(start["u"]), np.array(start["phi"]), int(start["p_index"])
    rows = []
    for e in range(int(start["n_events"]), stop):
        t = time.perf_counter()
        evals, ok = 0, True
        for kk in range(k + 1, int(flips["event_p_index"][e]) + 1):
            u = u * (kk / k) ** (1 / prm.nu)
            u, info = jc.relax(lat, u, jnp.asarray(phi), kk * prm.dp, prm, options=ro)
            evals, ok, k = evals + int(info.grad_evals), ok and bool(info.converged), kk
        phi[int(flips["event_cell"][e])] = float(flips["event_dry"][e])
        u, info = jc.relax(lat, u, jnp.asarray(phi), k * prm.dp, prm, options=ro)
        jax.block_until_ready(u)
        rows.append(
            dict(
                event=e,
                wall_s=time.perf_counter() - t,
                iterations=int(info.iterations),
                grad_evals=int(info.grad_evals),
                p_step_grad_evals=evals,
                grad_norm=float(info.grad_norm),
                converged=bool(info.converged) and ok,
            )
        )
    wall = np.array([r["wall_s"] for r in rows])
    ge = np.array([r["grad_evals"] + r["p_step_grad_evals"] for r in rows])
    return dict(
        events=len(rows),
        first_wall_s=float(wall[0]),
        wall_after_first_s=float(wall[1:].sum()),
        grad_evals=int(ge.sum()),
        median_grad_evals=float(np.median(ge)),
        nonconverged=[(r["event"], r["grad_norm"]) for r in rows if not r["converged"]],
        rows=rows,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="run directory (jaxcrack run) with checkpoints")
    ap.add_argument("--start", type=int, default=None, help="checkpoint to start from (events)")
    ap.add_argument("--stop", type=int, required=True, help="replay events up to this one")
    ap.add_argument(
        "--flips",
        type=Path,
        default=None,
        help="run dir whose newest checkpoint holds the flips (default: RUN)",
    )
    ap.add_argument("--solvers", nargs="+", default=["auto-current"])
    ap.add_argument("--out", type=Path, default=Path("replay.json"))
    args = ap.parse_args(argv)
    for s in args.solvers:
        relax_options(s)  # a bad spec fails before any run
    start = checkpoint_at(args.run, args.start)
    flips = checkpoint_at(args.flips or args.run, None)
    n_flips = len(flips["event_cell"])
    if not int(start["n_events"]) < args.stop <= n_flips:
        raise SystemExit(f"--stop must lie in ({int(start['n_events'])}, {n_flips}]")
    out = dict(run=str(args.run), start=int(start["n_events"]), stop=args.stop, runs={})
    for s in args.solvers:
        out["runs"][s] = replay(args.run, s, start, flips, args.stop)
        short = {k: v for k, v in out["runs"][s].items() if k != "rows"}
        print(f"{s}: {json.dumps(short)}", flush=True)
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
