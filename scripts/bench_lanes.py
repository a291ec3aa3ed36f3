"""Vmapped lanes against serial runs: throughput and lane utilisation (issue 11).

``B`` seeds of one case run (a) as one ``simulate_batch``-style batch (``jaxcrack.Runner`` with
``batched=True``, stepped call by call) and (b) one after another with the single-lane step,
both with the same run options, after a warm-up of each compiled step. Per batched call, lane
``b`` does ``E_b`` gradient evaluations of useful work (its pressure-step and flip
relaxations); a vmapped call costs at least ``B * max_b E_b`` lane-evaluations, because every
loop runs for its slowest lane. So::

    utilisation <= sum_calls sum_b E_b / (B * sum_calls max_b E_b)

an upper bound (the bound ignores that the passes inside a call are also in lockstep); it is
device independent. (c) ``simulate_batch(..., lanes="threads")``: each lane a single-lane
run on one of ``--workers`` host threads (default: the CPU cores); no lane waits for another.
(d) ``lanes="machine"``: the per-lane state machine, whose utilisation is measured (see
:func:`machine`), and whose flips are compared lane by lane with the serial runs.
Reported: events/s of each, their ratios to serial, the bound, for each p_search.

    python scripts/bench_lanes.py                    # 24x24, 8 seeds, 40 events, IP-like
    python scripts/bench_lanes.py --n 40 --events 50 --case s1
    python scripts/bench_lanes.py --modes serial,threads --events 300 --solver auto-current
    python scripts/bench_lanes.py --modes serial,machine --transitions lanes loop --events 150
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack.machine import TRANSITIONS, default_transitions  # noqa: E402

CASES = {"ip": (1e4, 1e3, 1e-2), "fig2": (1e5, 2e4, 1e-3), "s1": (1e4, 1e3, 1e-3)}


def batched(lat, gammas, prm, opts):
    r = jc.Runner(lat, gammas, prm, options=opts, batched=True, shard=False)
    useful = bound = 0
    t = time.perf_counter()
    while not r.finished:
        r.step()
        rec = r.last_record
        e = np.asarray(rec.p_step_grad_evals) + np.where(rec.flipped, rec.grad_evals, 0)
        useful += int(e.sum())
        bound += len(e) * int(e.max())
    wall = time.perf_counter() - t
    n = sum(x.n_events for x in r.results())
    return n, wall, useful / max(bound, 1)


def serial(lat, gammas, prm, opts):
    out, t = [], time.perf_counter()
    for g in gammas:
        out.append(_one(lat, g, prm, opts))
    return out, time.perf_counter() - t


def machine(lat, gammas, prm, opts, slots=None, transitions=True):
    """``simulate_batch(..., lanes="machine")`` stepped call by call (:mod:`jaxcrack.machine`):
    one compiled program, each lane in its own phase. Its utilisation is measured, not bounded:
    the lane-evaluations of the solvers' first stages (one per lane and trip at most) over
    ``B`` times the trips of the loop, also counted over the live lanes only (without the
    batch's tail), and over the trips that evaluated. ``transitions``: how the lanes' work
    runs (:data:`jaxcrack.machine.TRANSITIONS`; ``True``: the backend's default)."""
    r = jc.Runner(lat, gammas, prm, options=opts, batched=True, machine=transitions, slots=slots)
    t = time.perf_counter()
    while not r.finished:
        r.step()
    wall = time.perf_counter() - t
    st = jax.device_get(r.state.stats)
    B = len(gammas) if slots is None else min(slots, len(gammas))
    util = dict(
        trips=int(st.trips),
        lane_utilisation=round(int(st.evals) / max(B * int(st.trips), 1), 3),
        live_lane_utilisation=round(int(st.evals) / max(int(st.live), 1), 3),
        eval_utilisation=round(int(st.evals) / max(int(st.lockstep_evals), 1), 3),
        transitions=int(st.transitions),
    )
    return r.results(), wall, util


def same_flips(a, b):
    """Whether two results made the same flips (cell, new value and grid index of each), and
    the largest margin difference."""
    ea, eb = a.events, b.events
    same = a.n_events == b.n_events and all(
        np.array_equal(getattr(ea, k), getattr(eb, k)) for k in ("cell", "dry", "p_index")
    )
    dm = float(np.max(np.abs(ea.margin - eb.margin))) if same and a.n_events else None
    return same, dm


def parting(a, b):
    """Where two runs first part: the event index, both runs' cells and margins there, and
    whether both relaxations before it converged (``None`` where they do not part)."""
    ea, eb = a.events, b.events
    n = min(a.n_events, b.n_events)
    key = lambda e: np.stack([e.cell[:n], e.dry[:n], e.p_index[:n]])  # noqa: E731
    diff = np.flatnonzero(np.any(key(ea) != key(eb), axis=0))
    if not diff.size:
        return None if a.n_events == b.n_events else {"event": n}
    k = int(diff[0])
    return {
        "event": k,
        "cells": [int(ea.cell[k]), int(eb.cell[k])],
        "margins": [float(ea.margin[k]), float(eb.margin[k])],
        "converged_before": bool(ea.converged[:k].all() and eb.converged[:k].all()),
    }


def threaded(lat, gammas, prm, opts, workers):
    """``simulate_batch(..., lanes="threads")``: each lane a single-lane run on one of
    ``workers`` host threads; no lane waits for another, so its utilisation is 1 by
    construction (every loop iteration of a compiled step serves its own lane)."""
    t = time.perf_counter()
    res = jc.simulate_batch(
        lat, gammas, prm, **opts.to_dict(), progress=False, lanes="threads", workers=workers
    )
    return sum(r.n_events for r in res), time.perf_counter() - t


def _one(lat, g, prm, opts):
    r = jc.Runner(lat, g, prm, options=opts)
    while not r.finished:
        r.step()
    return r.results()[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=24)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--events", type=int, default=40)
    ap.add_argument("--case", default="ip", choices=sorted(CASES))
    ap.add_argument("--solver", default="auto", choices=jc.SOLVERS)
    ap.add_argument("--out", type=Path, default=Path("docs/benchmarks/lanes.json"))
    ap.add_argument(
        "--modes", default="vmap,serial,threads,machine", help="of vmap,serial,threads,machine"
    )
    ap.add_argument("--workers", type=int, default=None, help="threads (default: CPU cores)")
    ap.add_argument("--repeat", type=int, default=1, help="serial/machine pairs (medians)")
    ap.add_argument(
        "--slots", type=int, default=None, help="machine lanes at once (default: one per seed)"
    )
    ap.add_argument("--p-search", nargs="+", default=list(jc.P_SEARCHES), choices=jc.P_SEARCHES)
    ap.add_argument(
        "--transitions",
        nargs="+",
        default=None,
        choices=TRANSITIONS,
        help="machine modes to time, each beside the serial runs (default: the backend's); "
        "the first fills the machine_* keys, all go into machine_by_transitions",
    )
    a = ap.parse_args(argv)
    modes = a.modes.split(",")
    kinds = a.transitions or [default_transitions()]
    workers = a.workers or os.cpu_count() or 1
    K, G, dg = CASES[a.case]
    lat = jc.TriangularLattice(a.n, a.n)
    prm = jc.Params(K, G, dg)
    gammas = jnp.stack([jc.random_gamma(s, lat, dg) for s in range(a.seeds)])
    rows = []
    for ps in a.p_search:
        opts = jc.RunOptions(max_events=a.events, p_search=ps, solver=a.solver)
        warm = opts.replace(max_events=1)
        _one(lat, gammas[0], prm, warm)
        row = dict(p_search=ps)
        if "machine" in modes:
            # with slots, one run more than slots, so that the refill compiles here too
            for t in kinds:
                machine(lat, gammas[: a.slots + 1] if a.slots else gammas, prm, warm, a.slots, t)
        # serial first: it is the reference of the others. With --repeat, serial runs and the
        # machine alternate, and the medians (and the median of the pairwise ratios) are
        # reported, so that a slow spell of a shared machine does not fall on one side only.
        walls_s, walls_m = [], {t: [] for t in kinds}
        out_m = {}
        for _ in range(a.repeat):
            ref, ws = serial(lat, gammas, prm, opts)
            walls_s.append(ws)
            if "machine" in modes:
                for t in kinds:
                    out_m[t] = machine(lat, gammas, prm, opts, a.slots, t)
                    walls_m[t].append(out_m[t][1])
        ws = float(np.median(walls_s))
        ns = sum(x.n_events for x in ref)
        row.update(serial_events=ns, serial_wall_s=round(ws, 2),
                   serial_events_per_s=round(ns / ws, 2),
                   serial_walls_s=[round(w, 2) for w in walls_s])  # fmt: skip
        if "vmap" in modes:
            batched(lat, gammas, prm, warm)
            nb, wb, util = batched(lat, gammas, prm, opts)
            row.update(batch_events=nb, batch_wall_s=round(wb, 2),
                       batch_events_per_s=round(nb / wb, 2),
                       batch_over_serial=round((nb / wb) / (ns / ws), 3),
                       utilisation_upper_bound=round(util, 3))  # fmt: skip
        if "threads" in modes:
            nt, wt = threaded(lat, gammas, prm, opts, workers)
            row.update(threads_workers=workers, threads_events=nt, threads_wall_s=round(wt, 2),
                       threads_events_per_s=round(nt / wt, 2),
                       threads_over_serial=round((nt / wt) / (ns / ws), 3))  # fmt: skip
        if "machine" in modes:
            by = {}
            for t in kinds:
                res, _, mstats = out_m[t]
                wm = float(np.median(walls_m[t]))
                ratio = float(np.median(np.asarray(walls_s) / np.asarray(walls_m[t])))
                nm = sum(x.n_events for x in res)
                cmp = [same_flips(x, y) for x, y in zip(res, ref, strict=True)]
                dms = [d for _, d in cmp if d is not None]
                by[t] = dict(machine_events=nm, machine_wall_s=round(wm, 2),
                             machine_events_per_s=round(nm / wm, 2),
                             machine_walls_s=[round(w, 2) for w in walls_m[t]],
                             machine_over_serial=round(ratio, 3), **mstats,
                             machine_same_flips=sum(s for s, _ in cmp),
                             machine_partings={b: parting(x, y) for b, (x, y) in
                                               enumerate(zip(res, ref, strict=True))
                                               if not cmp[b][0]},
                             machine_max_margin_diff=max(dms) if dms else None)  # fmt: skip
            row.update(by[kinds[0]], machine_transitions=kinds[0], machine_by_transitions=by)
        rows.append(row)
        print(json.dumps(row), flush=True)
    meta = dict(case=a.case, solver=a.solver, n=a.n, seeds=a.seeds, events=a.events,
                jax=jax.__version__, backend=jax.default_backend(),
                date=time.strftime("%F"))  # fmt: skip
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(dict(meta=meta, runs=rows), indent=1) + "\n")
    print("wrote", a.out)


if __name__ == "__main__":
    main()
