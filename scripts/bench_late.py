"""Whole runs, not first events: relaxation cost as the layer dries (issue 11).

For each case (the IP-like and the Fig. 2 parameters of issue 11, 32x32, seed 0) and each
solver, one ``jaxcrack.simulate`` run to a dry fraction of 0.3 (``--dry``). Reported per run:
wall time, events, the median gradient evaluations of the relaxation after a flip in each
dry-fraction band, the pressure-step evaluations, non-converged events, and whether the flip
sequence (cell, p_index) equals the reference solver's (the first solver listed, ``auto`` by
default); where they part, the first differing event. The cost of one ``auto-current``
factorisation is measured in gradient equivalents (wall time of a factorisation divided by that
of one value-and-gradient evaluation, medians of interleaved calls).

A run is named by a *spec*: a solver name, optionally followed by ``:field=value`` pairs of
:class:`jaxcrack.RelaxOptions` (``auto:linear_solver=blockchol:auto_switch=100``), so the
same harness compares Newton's linear solver, the switch point and the forcing of the Newton
direction on whole runs.

``--count-ops`` also counts, event by event, the executed factorisations and solves of both
preconditioners (the current-stiffness block Cholesky and the FFT operator), the block
products and host Newton solves, and the curvature pairs the L-BFGS two-loops visited, and
reports the counted cost per flip: evaluations plus each of those at its measured in-loop
time in gradient equivalents, which is how issue 11's target counts, free of the wall-time
noise of a shared machine (it leaves out the line searches' and stages' own logic, so the
wall-based cost stays the upper bound). Counted runs are cached apart; their wall times carry
the callbacks and are not to compare.

Resumable: each finished run is stored in ``--cache`` (one .npz per case and spec) and not
recomputed; the summary JSON is rewritten at the end. Wall times of runs taken from the cache
come from the process that made them (``pid`` in the JSON).

    python scripts/bench_late.py                       # both cases, auto vs auto-current
    python scripts/bench_late.py --cases ip --dry 0.1  # a quicker look
    python scripts/bench_late.py --solvers auto auto:linear_solver=blockchol:auto_switch=100
    python scripts/bench_late.py --solvers auto-current auto-current:crawl_refresh=5 --count-ops
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import blockchol, lbfgs, newton, precond, step  # noqa: E402
from jaxcrack.mechanics import free_to_full, full_to_free, mechanical_energy  # noqa: E402
from jaxcrack.solvers import hess_blocks, preconditioner_factor  # noqa: E402
from jaxcrack.sweep_spec import SpecError, parse_seeds  # noqa: E402

CASES = {
    "ip": dict(K=1e4, G=1e3, dgamma=1e-2),
    "fig2": dict(K=1e5, G=2e4, dgamma=1e-3),
}

# Executed block-Cholesky factorisations, block solves and block matrix-vector products (the
# current-stiffness preconditioner; the "blockchol" Newton direction, whose CG steps each make
# one solve and one product), factorisations and solves of the FFT (uniform-state)
# preconditioner, SuperLU host solves and their host seconds, and the curvature pairs that the
# L-BFGS two-loop recursions visited, while counting() is on.
COUNTS = {
    "factorisations": 0,
    "solves": 0,
    "matvecs": 0,
    "fft_factorisations": 0,
    "fft_solves": 0,
    "host_solves": 0,
    "host_solve_s": 0.0,
    "two_loop_pairs": 0,
}


def _bump(key):
    def bump(_):
        COUNTS[key] += 1

    return bump


def counting():
    """Wrap ``blockchol.factorize_blocks``, ``blockchol.apply_inverse``, ``blockchol.matvec``,
    ``precond.factorize``, ``precond.apply_inverse``, ``lbfgs.two_loop`` (which adds the pairs
    it visits) and the SuperLU host solver (module attributes, looked up at trace time, also by
    the calls inside their own modules) so that every executed one increments :data:`COUNTS` (a
    host solve also adds its seconds, timed where it runs); returns the function that unwraps.
    The compiled steps are cached per lattice and options, and a step compiled before the wrap
    would count nothing, so those caches are cleared on both sides. Each count is a host
    callback (tens of microseconds), so a counted run's wall time is not one to compare."""
    fac, inv, host = blockchol.factorize_blocks, blockchol.apply_inverse, newton._host_solver
    mv = blockchol.matvec
    pfac, pinv = precond.factorize, precond.apply_inverse
    two = lbfgs.two_loop

    def counted_factorize(lattice, D, L, ridge):
        f = fac(lattice, D, L, ridge)
        jax.debug.callback(_bump("factorisations"), f.G[0, 0, 0])
        return f

    def counted_matvec(D, L, x):
        y = mv(D, L, x)
        jax.debug.callback(_bump("matvecs"), y[0])
        return y

    def counted_inverse(lattice, f, g):
        x = inv(lattice, f, g)
        jax.debug.callback(_bump("solves"), x[0])
        return x

    def counted_pfactorize(lattice, H_strip, *a, **k):
        f = pfac(lattice, H_strip, *a, **k)
        jax.debug.callback(_bump("fft_factorisations"), jax.tree_util.tree_leaves(f)[0])
        return f

    def counted_pinverse(lattice, f, g):
        x = pinv(lattice, f, g)
        jax.debug.callback(_bump("fft_solves"), x[0])
        return x

    def counted_two_loop(g, S, Y, rho, count, m, hinv=None):
        d = two(g, S, Y, rho, count, m, hinv)

        def add(n):
            COUNTS["two_loop_pairs"] += int(n)

        jax.debug.callback(add, jnp.minimum(count, m))
        return d

    def counted_host(lattice):
        solve = host(lattice)

        def run(kdata, g, ridge):
            t = time.perf_counter()
            x = solve(kdata, g, ridge)
            COUNTS["host_solves"] += 1
            COUNTS["host_solve_s"] += time.perf_counter() - t
            return x

        return run

    def clear():
        step._compiled_advance.cache_clear()
        newton._SOLVER_CACHE.clear()

    clear()
    blockchol.factorize_blocks, blockchol.apply_inverse = counted_factorize, counted_inverse
    blockchol.matvec = counted_matvec
    newton._host_solver = counted_host
    precond.factorize, precond.apply_inverse = counted_pfactorize, counted_pinverse
    lbfgs.two_loop = counted_two_loop

    def undo():
        blockchol.factorize_blocks, blockchol.apply_inverse, newton._host_solver = fac, inv, host
        blockchol.matvec = mv
        precond.factorize, precond.apply_inverse = pfac, pinv
        lbfgs.two_loop = two
        clear()

    return undo


BANDS = ((0.0, 0.02), (0.02, 0.05), (0.05, 0.1), (0.1, 0.2), (0.2, 0.3), (0.3, 1.0))


def relax_options(spec: str) -> jc.RelaxOptions:
    """``"auto:linear_solver=blockchol:auto_switch=100"`` -> the RelaxOptions it names."""
    name, *pairs = spec.split(":")
    types = {f.name: f.type for f in dataclasses.fields(jc.RelaxOptions)}
    kw = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        if key not in types or key == "solver":
            raise SystemExit(f"spec {spec!r}: {key!r} is not a RelaxOptions field")
        t = types[key]
        if "bool" in str(t):
            kw[key] = value.lower() in ("1", "true", "yes")
        elif "int" in str(t):
            kw[key] = int(value)
        elif "float" in str(t):
            kw[key] = float(value)
        else:
            kw[key] = value
    return jc.RelaxOptions(name, **kw)


def runner_for(lat, gamma, prm, ro: jc.RelaxOptions, **run_options) -> jc.Runner:
    """A single-lane :class:`jaxcrack.Runner` relaxing with ``ro``: the run options take its
    solver, gtol and maxiter (the Runner requires them to agree), plus ``run_options``."""
    opts = jc.RunOptions(solver=ro.solver, gtol=ro.gtol, maxiter=ro.maxiter, **run_options)
    return jc.Runner(lat, gamma, prm, options=opts, relax_options=ro)


def run_one(case, spec, n, dry, seed, cache: Path, count=False):
    """One run; with ``count`` what every event executed (:data:`COUNTS`, :func:`counting`) is
    recorded too, and the run is cached apart."""
    name = f"{case}-{n}x{n}-s{seed}-dry{dry:g}-{spec.replace(':', '_')}"
    f = cache / (name + ("-counted" if count else "") + ".npz")
    if f.exists():
        z = np.load(f)
        return {k: z[k] for k in z.files}
    undo = counting() if count else None
    try:
        out = _run(case, spec, n, dry, seed, count)
    finally:
        if undo is not None:
            undo()
    cache.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(".tmp.npz")
    np.savez(tmp, **out)
    tmp.replace(f)
    return out


def _run(case, spec, n, dry, seed, count):
    lat = jc.TriangularLattice(n, n)
    prm = jc.Params(**CASES[case])
    gamma = jc.random_gamma(seed, lat, prm.dgamma)
    runner = runner_for(lat, gamma, prm, relax_options(spec), stop_dry_fraction=dry)
    # The wall time of each step (one flip, with its pressure search) is the cost that
    # counts: a factorisation, a block solve or a host Newton direction costs time that the
    # gradient count does not show.
    event_wall = []
    # Counts per event: what the steps since the last event executed.
    event_ops = {k: [] for k in COUNTS}
    seen = dict(COUNTS)
    t0 = time.perf_counter()
    while not runner.finished:
        t = time.perf_counter()
        if runner.step():
            event_wall.append(time.perf_counter() - t)
            if count:
                jax.effects_barrier()
                for k in COUNTS:
                    event_ops[k].append(COUNTS[k] - seen[k])
                seen = dict(COUNTS)
    wall = time.perf_counter() - t0
    res = runner.results()[0]
    ev, ob = res.events, res.observables
    out = dict(
        cell=ev.cell,
        p_index=ev.p_index,
        grad_evals=ev.grad_evals,
        iterations=ev.iterations,
        p_step_grad_evals=ev.p_step_grad_evals,
        converged=ev.converged & ev.p_steps_converged,
        margin=ev.margin,
        dry_fraction=ob.dry_fraction,
        X_max=ob.X_max,
        X_0=ob.X_0,
        X_1=ob.X_1,
        wall_s=np.asarray(wall),
        event_wall_s=np.asarray(event_wall),
        stop_reason=np.asarray(res.stop_reason),
        pid=np.asarray(os.getpid()),
        u=res.u,
        phi=res.phi,
        p=np.asarray(res.p),
    )
    if count:
        out.update({f"event_{k}": np.asarray(v) for k, v in event_ops.items()})
    return out


def counted_cost(r, fc):
    """Cost of each event in gradient equivalents from the counts of a counted run (None
    otherwise): its evaluations (flip and pressure steps) plus each factorisation, solve,
    block product and host solve at its measured time over the in-loop time of one evaluation
    (``fc``, :func:`factor_cost`), as issue 11's target counts them, and the L-BFGS two-loop
    recursions at the in-loop time of a full one per pair. It leaves out the line searches'
    and stages' own logic, so it is the lower bound of the two costs."""
    if "event_factorisations" not in r or r["event_factorisations"].shape != r["grad_evals"].shape:
        return None
    unit_us = dict(
        factorisations=fc["factorize_in_loop_us"],
        solves=fc["solve_in_loop_us"],
        matvecs=fc["matvec_in_loop_us"],
        fft_factorisations=fc["fft_factorize_in_loop_us"],
        fft_solves=fc["fft_solve_in_loop_us"],
        host_solves=fc["host_solve_us"],
        two_loop_pairs=fc["two_loop_in_loop_us"] / fc["two_loop_memory"],
    )
    cost = (r["grad_evals"] + r["p_step_grad_evals"]).astype(float)
    for k, us in unit_us.items():
        if f"event_{k}" in r:  # runs counted before a count was added lack it
            cost = cost + r[f"event_{k}"] * us / fc["value_and_grad_in_loop_us"]
    return cost


def bands(r, grad_s=None, fc=None):
    """Per dry-fraction band: events, median and mean gradient evaluations, median iterations
    and, given the in-loop time of one value-and-gradient evaluation ``grad_s``, the median
    wall time per event in gradient equivalents (``median_cost_grads``: factorisations, block
    solves and host Newton directions counted at their wall time, as issue 11's target asks).
    For a counted run and the unit costs ``fc``, also the median counted cost
    (``median_counted_cost_grads``, :func:`counted_cost`) and the band's totals of each count."""
    out = {}
    wall = r.get("event_wall_s")
    counted = counted_cost(r, fc) if fc else None
    for lo, hi in BANDS:
        sel = (r["dry_fraction"] > lo) & (r["dry_fraction"] <= hi)
        if lo == 0.0:
            sel = r["dry_fraction"] <= hi
        if np.any(sel):
            out[f"{lo:g}-{hi:g}"] = dict(
                events=int(sel.sum()),
                median_grad_evals=float(np.median(r["grad_evals"][sel])),
                mean_grad_evals=float(np.mean(r["grad_evals"][sel])),
                median_iterations=float(np.median(r["iterations"][sel])),
            )
            if grad_s and wall is not None and wall.shape == r["grad_evals"].shape:
                out[f"{lo:g}-{hi:g}"]["median_cost_grads"] = float(np.median(wall[sel]) / grad_s)
            if counted is not None:
                b = out[f"{lo:g}-{hi:g}"]
                b["median_counted_cost_grads"] = float(np.median(counted[sel]))
                b["iterations"] = int(r["iterations"][sel].sum())
                for k in COUNTS:
                    if f"event_{k}" in r:
                        b[k] = float(r[f"event_{k}"][sel].sum())
    return out


DRY_LEVELS = (0.1, 0.2, 0.3)


def run_statistics(r, prm: jc.Params) -> dict:
    """What a physicist reads off one run, for the seed ensemble: the scaled pressure
    ``(p - 1)/dgamma`` of the first flip that brings the dry fraction to each of
    :data:`DRY_LEVELS`, the final ``X_max``, ``X_0`` and roughness ``Delta X``, and the exponent
    ``alpha'`` of ``Delta X ~ X_0^alpha'`` fitted on the run's events with ``X_0 < 1`` (Fig. 6;
    ``nan`` where fewer than two events qualify). Needs the per-event observables, which
    runs cached before they were stored lack (then ``{}``)."""
    if "X_0" not in r:
        return {}
    pp = (r["p_index"] * float(prm.dp) - 1.0) / float(prm.dgamma)
    out = {}
    for level in DRY_LEVELS:
        hit = np.nonzero(r["dry_fraction"] >= level - 1e-12)[0]
        out[f"p_scaled_at_dry_{level:g}"] = float(pp[hit[0]]) if hit.size else float("nan")
    dx = np.asarray(jc.observables.delta_x(r["X_0"], r["X_1"]))
    out.update(X_max=float(r["X_max"][-1]), X_0=float(r["X_0"][-1]), delta_X=float(dx[-1]))
    try:
        out["alpha_prime"] = jc.observables.alpha_prime(r["X_0"], dx)[0]
    except ValueError:
        out["alpha_prime"] = float("nan")
    return out


def ensemble(rows_by_seed: dict, solvers: list) -> dict:
    """Seed-ensemble summary of one case: per spec, the mean and standard deviation over the
    seeds of each :func:`run_statistics` entry; for every spec after the reference, the mean
    paired difference (spec - reference, seed by seed) with its standard error, the seeds whose
    flips equal the reference's and the events where the others part, and the wall-time ratio
    (reference / spec: > 1 means the spec is faster) as the median over seeds and as the ratio
    of sums. A solver that changes which nearby minimum a relaxation reaches may part from the
    reference run; the physics is unchanged if the paired differences are within the
    seed-to-seed scatter, and the parted runs that end in the reference's dry set at its
    pressure (``rejoined_seeds``) have reordered flips, not changed the outcome. Wall times
    are after each run's first step (which compiles)."""
    seeds = sorted(rows_by_seed)
    ref = solvers[0]
    out = {"seeds": seeds, "reference": ref, "specs": {}}
    for s in solvers:
        stats = [rows_by_seed[k][s]["statistics"] for k in seeds]
        keys = sorted(stats[0]) if stats and stats[0] else []
        row = {
            "mean": {k: float(np.nanmean([st[k] for st in stats])) for k in keys},
            "std": {k: float(np.nanstd([st[k] for st in stats], ddof=1)) for k in keys}
            if len(seeds) > 1
            else {},
            "nonconverged": int(sum(rows_by_seed[k][s]["nonconverged"] for k in seeds)),
            "wall_s": float(sum(rows_by_seed[k][s]["wall_s"] for k in seeds)),
            "wall_after_first_s": float(
                sum(rows_by_seed[k][s]["wall_after_first_s"] for k in seeds)
            ),
        }
        if s != ref:
            base = [rows_by_seed[q][ref]["statistics"] for q in seeds]
            diffs = {
                k: np.array([st[k] - b0[k] for st, b0 in zip(stats, base, strict=True)])
                for k in keys
            }
            row["paired_diff_mean"] = {k: float(np.nanmean(d)) for k, d in diffs.items()}
            row["paired_diff_stderr"] = {
                k: float(np.nanstd(d, ddof=1) / np.sqrt(np.isfinite(d).sum()))
                for k, d in diffs.items()
                if np.isfinite(d).sum() > 1
            }
            same = [k for k in seeds if rows_by_seed[k][s]["same_flips_as_reference"]]
            row["same_flips_seeds"] = same
            row["parting_events"] = {
                str(k): rows_by_seed[k][s]["first_differing_event"] for k in seeds if k not in same
            }
            # Parted runs whose final dry set and grid pressure equal the reference's.
            row["rejoined_seeds"] = [
                k
                for k in seeds
                if k not in same
                and rows_by_seed[k][s]["final_cells_differing"] == 0
                and rows_by_seed[k][s]["final_p_index_diff"] == 0
            ]
            w = "wall_after_first_s"
            ratios = [rows_by_seed[k][ref][w] / rows_by_seed[k][s][w] for k in seeds]
            row["wall_ratio_median"] = float(np.median(ratios))
            row["wall_ratio_of_sums"] = out["specs"][ref][w] / row[w]
            evals = [
                rows_by_seed[k][ref]["total_grad_evals"] / rows_by_seed[k][s]["total_grad_evals"]
                for k in seeds
            ]
            row["grad_evals_ratio_median"] = float(np.median(evals))
        out["specs"][s] = row
    return out


def compare(runs: dict, solvers: list, fc: dict, prm: jc.Params) -> dict:
    """One seed's rows: for each spec its run's totals, cost by dry-fraction band, whether its
    flips equal the reference's (the first spec) and where they part, and its
    :func:`run_statistics`."""
    grad_s = fc["value_and_grad_in_loop_us"] * 1e-6
    ref = runs[solvers[0]]
    rows = {}
    for s, r in runs.items():
        k = min(len(ref["cell"]), len(r["cell"]))
        same = (ref["cell"][:k] == r["cell"][:k]) & (ref["p_index"][:k] == r["p_index"][:k])
        if same.all():
            first_diff = None if len(ref["cell"]) == len(r["cell"]) else k
        else:
            first_diff = int(np.argmin(same))
        common = k if first_diff is None else first_diff
        margin_diff = (
            float(np.max(np.abs(ref["margin"][:common] - r["margin"][:common]))) if common else 0.0
        )
        rows[s] = dict(
            events=int(len(r["cell"])),
            wall_s=float(r["wall_s"]),
            # Without the first step (pressure search and flip), which compiles the step.
            wall_after_first_s=float(r["wall_s"] - r["event_wall_s"][0])
            if r["event_wall_s"].size
            else 0.0,
            pid=int(r["pid"]) if "pid" in r else None,
            stop_reason=str(r["stop_reason"]),
            nonconverged=int((~r["converged"]).sum()),
            total_grad_evals=int(r["grad_evals"].sum() + r["p_step_grad_evals"].sum()),
            flip_grad_evals=int(r["grad_evals"].sum()),
            p_step_grad_evals=int(r["p_step_grad_evals"].sum()),
            flip_iterations=int(r["iterations"].sum()),
            same_flips_as_reference=first_diff is None,
            first_differing_event=first_diff,
            max_margin_diff_common=margin_diff,
            # Where runs part, whether they come together again: the cells whose final state
            # differs from the reference's and the final grid pressures' difference.
            final_cells_differing=int(np.sum(np.asarray(ref["phi"]) != np.asarray(r["phi"]))),
            final_p_index_diff=int(r["p_index"][-1] - ref["p_index"][-1]) if k else 0,
            bands=bands(r, grad_s, fc),
            statistics=run_statistics(r, prm),
        )
        cost = counted_cost(r, fc)
        if cost is not None:
            rows[s].update(
                {k: float(r[f"event_{k}"].sum()) for k in COUNTS if f"event_{k}" in r},
                counted_cost_grads=float(cost.sum()),
            )
    return rows


def seed_list(text: str) -> list:
    """``--seeds`` as the command line's ``jaxcrack run --seeds`` reads it (``START:STOP``, STOP
    exclusive, or ``a,b,c``: :func:`jaxcrack.sweep_spec.parse_seeds`); bad input exits naming
    the flag."""
    try:
        return parse_seeds(text, "--seeds")
    except SpecError as e:
        raise SystemExit(str(e)) from None


def factor_cost(n, case, rounds=20):
    """Unit costs for the harness: one evaluation (dispatched and inside a compiled loop), an
    auto-current factorisation and block solve, a host Newton solve, a two-loop, a block product
    and the FFT preconditioner's factorisation and solve; times in microseconds."""
    lat = jc.TriangularLattice(n, n)
    prm = jc.Params(**CASES[case])
    p = float(jc.analytic.onset_pressure(prm.K, prm.G, prm.dgamma))
    u = jc.analytic.uniaxial_displacement(lat, p, prm.K, prm.G)
    x = full_to_free(lat, u)
    phi = jnp.zeros(lat.num_cells)
    vg = jax.jit(
        jax.value_and_grad(lambda x: mechanical_energy(lat, free_to_full(lat, x), phi, p, prm))
    )

    @jax.jit
    def fac(x):
        f = blockchol.factorize(lat, hess_blocks(lat, prm)(x), 1e-8)
        return f

    @jax.jit
    def sol(f, g):
        return blockchol.apply_inverse(lat, f, g)

    # One host Newton direction (SciPy SuperLU through the callback, assembly included), the
    # Newton stages' default: a unit measured here rather than the seconds a counted run
    # timed, which a busy machine inflates.
    k0 = hess_blocks(lat, prm)(x)
    hsolve = jax.jit(lambda k, g: newton.sparse_solve(lat, k, g, 1e-10))

    f0 = fac(x)
    jax.block_until_ready((vg(x), sol(f0, x), hsolve(k0, x)))
    tv, tf, ts, th = [], [], [], []
    for _ in range(rounds):
        t = time.perf_counter()
        jax.block_until_ready(vg(x))
        tv.append(time.perf_counter() - t)
        t = time.perf_counter()
        jax.block_until_ready(fac(x))
        tf.append(time.perf_counter() - t)
        t = time.perf_counter()
        jax.block_until_ready(sol(f0, x))
        ts.append(time.perf_counter() - t)
        t = time.perf_counter()
        jax.block_until_ready(hsolve(k0, x))
        th.append(time.perf_counter() - t)
    mv, mf, ms, mh = map(np.median, (tv, tf, ts, th))

    # One evaluation inside compiled code (no dispatch), as the solvers' loops run it.
    @jax.jit
    def chain(x):
        return jax.lax.fori_loop(0, 100, lambda i, x: x - 1e-12 * vg(x)[1], x)

    # The other two pieces of an iteration of auto-current's current-stiffness stages, inside
    # compiled code too: the L-BFGS two-loop recursion over a full history of
    # RelaxOptions().current_memory pairs, and one block solve.
    m = jc.RelaxOptions().current_memory
    rng = np.random.default_rng(0)
    S = jnp.asarray(rng.standard_normal((m, x.size)))
    Y = S + 0.3 * jnp.asarray(rng.standard_normal((m, x.size)))
    rho = 1.0 / jnp.sum(S * Y, axis=1)
    count = jnp.asarray(m + 1)

    @jax.jit
    def chain_two_loop(x):
        step = lambda i, x: x + 1e-12 * lbfgs.two_loop(x, S, Y, rho, count, m)  # noqa: E731
        return jax.lax.fori_loop(0, 100, step, x)

    D, L = blockchol.assemble(lat, hess_blocks(lat, prm)(x))

    @jax.jit
    def chain_matvec(x):
        step = lambda i, x: x + 1e-12 * blockchol.matvec(D, L, x)  # noqa: E731
        return jax.lax.fori_loop(0, 100, step, x)

    @jax.jit
    def chain_solve(f, x):
        step = lambda i, x: x + 1e-12 * blockchol.apply_inverse(lat, f, x)  # noqa: E731
        return jax.lax.fori_loop(0, 100, step, x)

    def in_loop(f, *a):
        jax.block_until_ready(f(*a))
        times = []
        for _ in range(5):
            t = time.perf_counter()
            jax.block_until_ready(f(*a))
            times.append((time.perf_counter() - t) / 100)
        return float(np.median(times))

    # A current-stiffness factorisation (element Hessians included) inside compiled code: a
    # dispatched one also allocates and returns its 3 MB of factors (32x32), which made it
    # 1.6-1.7x dearer than inside the relaxations (session 21). Each round feeds the next, so
    # none is hoisted.
    @jax.jit
    def chain_fac(x):
        step = lambda i, x: x + 1e-30 * fac(x).G[0, 0, 0]  # noqa: E731
        return jax.lax.fori_loop(0, 100, step, x)

    # The FFT preconditioner of auto's first stage: its factorisation and one solve.
    pf = jax.jit(lambda x: preconditioner_factor(lat, p, prm, x))
    pf0 = pf(x)

    @jax.jit
    def chain_pfac(x):
        step = lambda i, x: x + 1e-12 * jax.tree_util.tree_leaves(pf(x))[0].real.ravel()[0]  # noqa: E731
        return jax.lax.fori_loop(0, 100, step, x)

    @jax.jit
    def chain_psolve(f, x):
        step = lambda i, x: x + 1e-12 * precond.apply_inverse(lat, f, x)  # noqa: E731
        return jax.lax.fori_loop(0, 100, step, x)

    tl = in_loop(chain, x)
    return dict(
        value_and_grad_us=mv * 1e6,
        value_and_grad_in_loop_us=tl * 1e6,
        factorize_us=mf * 1e6,
        solve_us=ms * 1e6,
        # Dispatched calls over dispatched evaluations (kept for older JSON); the costs inside
        # compiled code are the *_in_loop_us fields over value_and_grad_in_loop_us.
        factorize_in_grads=mf / mv,
        solve_in_grads=ms / mv,
        two_loop_memory=m,
        two_loop_in_loop_us=in_loop(chain_two_loop, x) * 1e6,
        solve_in_loop_us=in_loop(chain_solve, f0, x) * 1e6,
        matvec_in_loop_us=in_loop(chain_matvec, x) * 1e6,
        factorize_in_loop_us=in_loop(chain_fac, x) * 1e6,
        host_solve_us=mh * 1e6,
        fft_factorize_in_loop_us=in_loop(chain_pfac, x) * 1e6,
        fft_solve_in_loop_us=in_loop(chain_psolve, pf0, x) * 1e6,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="ip,fig2")
    ap.add_argument(
        "--solvers",
        nargs="+",
        default=["auto", "auto-current"],
        help="specs: solver[:field=value...] of RelaxOptions; the first is the reference",
    )
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--dry", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--seeds",
        default=None,
        help="a seed ensemble instead of --seed (0:8, STOP exclusive, or 0,3,5): every spec "
        "runs every seed, and the JSON adds each seed's rows and the ensemble's statistics "
        "(paired differences)",
    )
    ap.add_argument("--cache", default="scripts/.cache/bench_late")
    ap.add_argument("--out", default="docs/benchmarks/late_stage.json")
    ap.add_argument(
        "--count-ops",
        action="store_true",
        help="count the factorisations, block solves and host solves of every event and "
        "report the counted cost per flip (host callbacks: its wall times are not to compare)",
    )
    args = ap.parse_args(argv)
    cache = Path(args.cache)
    solvers = [x for s in args.solvers for x in s.split(",")]
    for s in solvers:
        relax_options(s)  # a bad spec fails before any run
    seeds = seed_list(args.seeds) if args.seeds is not None else [args.seed]
    summary = dict(n=args.n, dry=args.dry, seed=seeds[0], cases={})
    if len(seeds) > 1:
        summary["seeds"] = seeds
    for case in args.cases.split(","):
        fc = None
        by_seed = {}
        for seed in seeds:
            runs = {}
            for s in solvers:
                print(f"[{case} seed {seed}] {s} ...", flush=True)
                runs[s] = run_one(case, s, args.n, args.dry, seed, cache, args.count_ops)
                r = runs[s]
                print(
                    f"[{case} seed {seed}] {s}: {len(r['cell'])} events, "
                    f"{float(r['wall_s']):.1f} s, nonconverged {int((~r['converged']).sum())}",
                    flush=True,
                )
            if fc is None:
                fc = factor_cost(args.n, case)
            by_seed[seed] = compare(runs, solvers, fc, jc.Params(**CASES[case]))
            for s, row in by_seed[seed].items():
                print(f"[{case} seed {seed}] {s}: {json.dumps(row, indent=None)}", flush=True)
        summary["cases"][case] = dict(params=CASES[case], runs=by_seed[seeds[0]])
        if len(seeds) > 1:
            summary["cases"][case]["seeds"] = {str(k): v for k, v in by_seed.items()}
            summary["cases"][case]["ensemble"] = ens = ensemble(by_seed, solvers)
            print(f"[{case}] ensemble: {json.dumps(ens, indent=None)}", flush=True)
        summary["cases"][case]["factorization"] = fc
        print(f"[{case}] factorisation: {fc}", flush=True)
    summary["machine"] = dict(loadavg=list(os.getloadavg()), pid=os.getpid())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
