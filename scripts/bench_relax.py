#!/usr/bin/env python
"""Benchmark harness for the mechanical relaxation (issue 4; results: docs/benchmarks.md).

Every solver relaxes the *same* warm starts, in one process, so that ratios between solvers
hold on a noisy machine.

1. **Reference trajectory.** ``jaxcrack.simulate`` with the default solver (``"auto"``), the
   benchmark ``gtol`` and ``snapshot_every=1`` for the scenario's events (fixed seed 0).
2. **Warm starts.** For every event ``k``: the relaxed state after event ``k-1`` (for ``k = 0``
   the relaxed onset state the run started from), scaled by ``(p_k/p_{k-1})^(1/nu)``, with
   ``phi`` after flip ``k`` and ``p = p_k``. This is the relaxation the driver does after a flip,
   without the pressure steps that may precede it.
3. **Reference relaxation** of every warm start with ``"auto"`` at ``gtol/100``; where that does
   not converge, ``"lbfgs"`` polishes from there. Events whose reference still misses
   ``gtol/100`` are counted (``ref_converged_fraction``) and listed.
4. **Every solver** relaxes every warm start (slow solvers: an evenly spaced subset, see
   ``--max-events-slow``), timed one call at a time with ``block_until_ready``. The first call is
   repeated: compile time = first call - second call. Reported per solver: gradient-equivalent
   evaluations per event (``RelaxInfo.grad_evals`` as is; a Hessian-vector product counts 2),
   wall time per event, compile time, final ``max|grad|``, converged fraction, and the accuracy
   ``max_{events, cells} |tr U - tr U_ref|``.

Scenarios (seed 0): S1 40x40, K=1e4, G=1e3, 200 events; S2 80x80, K=1e5, G=2e4, 100 events;
S3 40x40, K=G=1e3 (shear bands), 50 events; S4 8 seeds of S1 through ``simulate_batch``, 50
events, as events per second for the whole batch; ``micro``: one energy+gradient evaluation at
40x40 and 80x80 against a memory-traffic lower bound. ``--fig2``: the full Fig. 2 run (80x80,
K=1e5, G=2e4, until X_max >= 0.5) with the default solver.

Usage::

    .venv/bin/python scripts/bench_relax.py --out bench.json --markdown bench.md
    .venv/bin/python scripts/bench_relax.py --scenarios S1 --solvers plbfgs,jaxopt-lbfgs
    .venv/bin/python scripts/bench_relax.py --scenarios S2 --max-events-slow 20
    .venv/bin/python scripts/bench_relax.py --scenarios micro --fig2
    .venv/bin/python scripts/bench_relax.py --quick          # seconds; used by the tests

Nothing here assumes a CPU: on a CUDA machine it runs unchanged (``jax.devices()`` is printed
and recorded).
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
import warnings  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import jaxlib  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import analytic  # noqa: E402
from jaxcrack.mechanics import free_to_full, full_to_free  # noqa: E402

SCENARIOS = {
    "S1": dict(nx=40, ny=40, K=1e4, G=1e3, dgamma=1e-3, events=200),
    "S2": dict(nx=80, ny=80, K=1e5, G=2e4, dgamma=1e-3, events=100),
    "S3": dict(nx=40, ny=40, K=1e3, G=1e3, dgamma=1e-3, events=50),
    "S4": dict(nx=40, ny=40, K=1e4, G=1e3, dgamma=1e-3, events=50, batch=8),
}
QUICK_SCENARIOS = {
    "S1": dict(nx=10, ny=10, K=1e4, G=1e3, dgamma=1e-3, events=3),
    "S2": dict(nx=12, ny=12, K=1e5, G=2e4, dgamma=1e-3, events=3),
    "S3": dict(nx=10, ny=10, K=1e3, G=1e3, dgamma=1e-3, events=3),
    "S4": dict(nx=10, ny=10, K=1e4, G=1e3, dgamma=1e-3, events=3, batch=2),
}
FIG2 = dict(nx=80, ny=80, K=1e5, G=2e4, dgamma=1e-3, stop_depth=0.5)
SEED = 0
SLOW_SOLVERS = ("jaxopt-ncg", "jaxopt-lbfgs")
S4_SOLVERS = ("auto", "lbfgs", "jaxopt-lbfgs")
REFERENCE_SOLVER = "auto"

# Per-solver columns of a relaxation scenario (S1-S3); tests/test_bench.py checks them.
SOLVER_COLUMNS = (
    "events_run",
    "subset",
    "grad_evals_median",
    "grad_evals_mean",
    "iterations_median",
    "wall_ms_median",
    "wall_ms_mean",
    "compile_s",
    "grad_norm_median",
    "grad_norm_max",
    "converged_fraction",
    "accuracy_max_dtrU",
    "accuracy_median_dtrU",
    "accuracy_max_dtrU_stiff",
    "flat_cells_max",
    "dE_max",
    "error",
)
S4_COLUMNS = (
    "lanes",
    "events_total",
    "wall_s",
    "events_per_s",
    "compile_s",
    "single_lane_events_per_s",
    "batch_speedup",
    "converged_fraction",
    "grad_evals_median",
    "error",
)


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------
# machine
# ------------------------------------------------------------------------------------------


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def machine_info():
    return dict(
        cpu=cpu_model(),
        cores=os.cpu_count(),
        loadavg_start=loadavg(),
        platform=platform.platform(),
        python=platform.python_version(),
        jax=jax.__version__,
        jaxlib=jaxlib.__version__,
        jaxcrack=getattr(jc, "__version__", "?"),
        backend=jax.default_backend(),
        devices=[str(d) for d in jax.devices()],
        x64=bool(jax.config.read("jax_enable_x64")),
        git=git_info(),
    )


def git_info():
    """Commit and the number of modified/untracked files under src/ (None without git)."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "src"], cwd=root, capture_output=True, text=True
        ).stdout.splitlines()
    except OSError:
        return None
    return dict(commit=head or None, src_changes=len(dirty))


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------


def block(tree):
    return jax.block_until_ready(tree)


def info_np(info):
    return dict(
        iterations=int(info.iterations),
        grad_evals=int(info.grad_evals),
        grad_norm=float(info.grad_norm),
        converged=bool(info.converged),
    )


def finite_or_none(x):
    x = float(x)
    return x if np.isfinite(x) else None


def stat(a, f):
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    return float(f(a)) if a.size else None


def even_subset(n, m):
    """``m`` evenly spaced indices in ``range(n)`` (all of them when ``m <= 0`` or ``m >= n``)."""
    if m <= 0 or m >= n:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, m).round().astype(int).tolist()))


def make_problem(cfg, seed=SEED):
    lat = jc.TriangularLattice(cfg["nx"], cfg["ny"])
    params = jc.Params(K=cfg["K"], G=cfg["G"], dgamma=cfg["dgamma"])
    gamma = jc.random_gamma(seed, lat, params.dgamma)
    return lat, params, gamma


_energy_jit = jax.jit(jc.mechanical_energy, static_argnums=0)
_trU_jit = jax.jit(jc.volumetric_strain, static_argnums=0)


# ------------------------------------------------------------------------------------------
# reference trajectory, warm starts, reference relaxations
# ------------------------------------------------------------------------------------------


def reference(lat, params, gamma, n_events, gtol, maxiter, solver="auto"):
    """Reference run and the per-event warm starts / reference relaxations (``solver``)."""
    nu = params.nu
    log(f"  reference trajectory: simulate(solver={solver!r}, gtol={gtol:g}, {n_events} events)")
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always", RuntimeWarning)
        res = jc.simulate(
            lat,
            gamma,
            params,
            max_events=n_events,
            snapshot_every=1,
            solver=solver,
            gtol=gtol,
            maxiter=maxiter,
            progress=False,
        )
    t_run = time.perf_counter() - t0
    ev = res.events
    n = res.n_events
    snaps = {s.event: s for s in res.snapshots}
    # The relaxed state the run started from (event 0's predecessor), rebuilt as the driver
    # builds it: the analytic uniaxial state at the start index, relaxed at fixed phi = 0.
    p0 = res.onset_index * float(params.dp)
    u_init = analytic.uniaxial_displacement(lat, p0, params.K, params.G, params.nu)
    u_init, _ = jc.relax(
        lat, u_init, np.zeros(lat.num_cells), p0, params, solver=solver, gtol=gtol, maxiter=maxiter
    )
    prev_u, prev_p, prev_phi = np.asarray(u_init), p0, np.zeros(lat.num_cells)
    warm = []
    for k in range(n):
        pk = float(ev.p[k])
        scale = (pk / prev_p) ** (1.0 / nu) if prev_p > 0 else 1.0
        phi = prev_phi.copy()
        phi[int(ev.cell[k])] = float(ev.dry[k])
        if k + 1 in snaps:
            assert np.array_equal(phi, np.asarray(snaps[k + 1].phi)), "snapshot phi mismatch"
        warm.append(dict(u0=prev_u * scale, phi=phi, p=pk))
        if k + 1 not in snaps:
            raise RuntimeError(f"no snapshot after event {k + 1}")
        s = snaps[k + 1]
        prev_u, prev_p, prev_phi = np.asarray(s.u), float(s.p), np.asarray(s.phi)

    # Reference relaxations, 100x tighter.
    rgtol = gtol / 100.0
    log(f"  reference relaxations: {solver} at gtol/100 = {rgtol:g} for {n} warm starts")
    t1 = time.perf_counter()
    ref_trU, ref_E, ref_info = [], [], []
    for k, wk in enumerate(warm):
        u, info = block(
            jc.relax(
                lat,
                wk["u0"],
                wk["phi"],
                wk["p"],
                params,
                solver=solver,
                gtol=rgtol,
                maxiter=maxiter,
            )
        )
        d = info_np(info)
        d["solver"] = solver
        if not d["converged"]:
            u2, info2 = block(
                jc.relax(
                    lat,
                    u,
                    wk["phi"],
                    wk["p"],
                    params,
                    solver="lbfgs",
                    gtol=rgtol,
                    maxiter=maxiter,
                )
            )
            d2 = info_np(info2)
            if d2["grad_norm"] < d["grad_norm"] or d2["converged"]:
                u = u2
                d = dict(
                    d2, solver=f"{solver}+lbfgs", grad_evals=d["grad_evals"] + d2["grad_evals"]
                )
        ref_info.append(d)
        ref_trU.append(np.asarray(_trU_jit(lat, u)))
        ref_E.append(float(_energy_jit(lat, u, jnp.asarray(wk["phi"]), wk["p"], params)))
        if not d["converged"]:
            log(f"    event {k}: reference reaches only max|grad| = {d['grad_norm']:.3g}")
    t_ref = time.perf_counter() - t1
    gn = [d["grad_norm"] for d in ref_info]
    summary = dict(
        solver=solver,
        gtol=gtol,
        ref_gtol=rgtol,
        events=n,
        stop_reason=res.stop_reason,
        wall_s=t_run,
        events_per_s=n / t_run if t_run > 0 else None,
        trajectory_grad_evals_median=stat(ev.grad_evals, np.median),
        trajectory_grad_evals_incl_p_steps_mean=stat(
            np.asarray(ev.grad_evals) + np.asarray(ev.p_step_grad_evals), np.mean
        ),
        trajectory_converged_fraction=float(
            np.mean(np.asarray(ev.converged) & np.asarray(ev.p_steps_converged))
        )
        if n
        else None,
        trajectory_warnings=len(w),
        p_first=float(ev.p[0]) if n else None,
        p_last=float(ev.p[-1]) if n else None,
        ref_relax_wall_s=t_ref,
        ref_converged_fraction=float(np.mean([d["converged"] for d in ref_info])) if n else None,
        ref_not_converged_events=[k for k, d in enumerate(ref_info) if not d["converged"]],
        ref_grad_norm_median=stat(gn, np.median),
        ref_grad_norm_max=stat(gn, np.max),
        ref_grad_evals_median=stat([d["grad_evals"] for d in ref_info], np.median),
    )
    return summary, warm, ref_trU, ref_E


# ------------------------------------------------------------------------------------------
# per-solver benchmark on fixed warm starts
# ------------------------------------------------------------------------------------------


def bench_solver(lat, params, solver, warm, ref_trU, ref_E, idx, gtol, maxiter, budget_s):
    def run(k):
        wk = warm[k]
        t = time.perf_counter()
        u, info = block(
            jc.relax(
                lat,
                wk["u0"],
                wk["phi"],
                wk["p"],
                params,
                solver=solver,
                gtol=gtol,
                maxiter=maxiter,
            )
        )
        return u, info, time.perf_counter() - t

    rows = []
    _, _, t_first = run(idx[0])
    t_start = time.perf_counter()
    truncated = False
    for j, k in enumerate(idx):
        u, info, dt = run(k)
        if j == 0:
            compile_s = max(t_first - dt, 0.0)
        d = info_np(info)
        trU = np.asarray(_trU_jit(lat, u))
        # Dry cells expanded past 1/b (in both states) have zero energy: their tr U is not
        # determined by the minimum (a zero-stiffness mode), so report the rest separately.
        flat = (warm[k]["phi"] > 0.5) & (trU > 1 / params.b) & (ref_trU[k] > 1 / params.b)
        dtr = np.abs(trU - ref_trU[k])
        E = float(_energy_jit(lat, u, jnp.asarray(warm[k]["phi"]), warm[k]["p"], params))
        d.update(
            event=int(k),
            wall_s=dt,
            dtrU=float(np.max(dtr)),
            dtrU_stiff=float(np.max(dtr[~flat])) if np.any(~flat) else 0.0,
            flat_cells=int(np.sum(flat)),
            dE=E - ref_E[k],
        )
        rows.append(d)
        if budget_s and time.perf_counter() - t_start > budget_s and j < len(idx) - 1:
            truncated = True
            break
    return rows, compile_s, truncated


def summarize(rows, compile_s, subset_note, truncated):
    ge = [r["grad_evals"] for r in rows]
    wall = [r["wall_s"] * 1e3 for r in rows]
    gn = [r["grad_norm"] for r in rows]
    acc = [r["dtrU"] for r in rows]
    return dict(
        events_run=len(rows),
        subset=subset_note + (" (truncated by --solver-budget)" if truncated else ""),
        grad_evals_median=stat(ge, np.median),
        grad_evals_mean=stat(ge, np.mean),
        iterations_median=stat([r["iterations"] for r in rows], np.median),
        wall_ms_median=stat(wall, np.median),
        wall_ms_mean=stat(wall, np.mean),
        compile_s=compile_s,
        grad_norm_median=stat(gn, np.median),
        grad_norm_max=finite_or_none(np.max(gn)) if gn else None,
        converged_fraction=float(np.mean([r["converged"] for r in rows])) if rows else None,
        accuracy_max_dtrU=finite_or_none(np.max(acc)) if acc else None,
        accuracy_median_dtrU=stat(acc, np.median),
        accuracy_max_dtrU_stiff=finite_or_none(np.max([r["dtrU_stiff"] for r in rows]))
        if rows
        else None,
        flat_cells_max=int(max(r["flat_cells"] for r in rows)) if rows else None,
        dE_max=finite_or_none(np.max(np.abs([r["dE"] for r in rows]))) if rows else None,
        error=None,
    )


def default_solver_name(results, warm_info):
    """The benchmarked solver that reproduces the default solver on event 0 exactly, if any."""
    for name, r in results.items():
        rows = r.get("per_event") or []
        if rows and rows[0]["event"] == 0 and warm_info is not None:
            a = rows[0]
            if (a["iterations"], a["grad_evals"]) == (
                warm_info["iterations"],
                warm_info["grad_evals"],
            ) and a["grad_norm"] == warm_info["grad_norm"]:
                return name
    return None


def ratios(results, default, baseline="jaxopt-lbfgs"):
    """default / baseline on the events both ran."""
    if default not in results or baseline not in results:
        return None
    a = {r["event"]: r for r in results[default].get("per_event") or []}
    b = {r["event"]: r for r in results[baseline].get("per_event") or []}
    common = sorted(set(a) & set(b))
    if not common:
        return None

    def med(rows, key):
        return float(np.median([r[key] for r in rows]))

    ra, rb = [a[k] for k in common], [b[k] for k in common]
    ge_a, ge_b = med(ra, "grad_evals"), med(rb, "grad_evals")
    w_a, w_b = med(ra, "wall_s"), med(rb, "wall_s")
    return dict(
        default=default,
        baseline=baseline,
        common_events=len(common),
        grad_evals_median_default=ge_a,
        grad_evals_median_baseline=ge_b,
        grad_evals_ratio=ge_a / ge_b if ge_b else None,
        grad_evals_ratio_of_sums=sum(r["grad_evals"] for r in ra)
        / max(sum(r["grad_evals"] for r in rb), 1),
        wall_ms_median_default=w_a * 1e3,
        wall_ms_median_baseline=w_b * 1e3,
        wall_speedup=w_b / w_a if w_a else None,
        wall_speedup_of_sums=sum(r["wall_s"] for r in rb) / sum(r["wall_s"] for r in ra),
        accuracy_default=float(max(r["dtrU"] for r in ra)),
        accuracy_baseline=float(max(r["dtrU"] for r in rb)),
        accuracy_stiff_default=float(max(r.get("dtrU_stiff", np.nan) for r in ra)),
        accuracy_stiff_baseline=float(max(r.get("dtrU_stiff", np.nan) for r in rb)),
        converged_default=float(np.mean([r["converged"] for r in ra])),
        converged_baseline=float(np.mean([r["converged"] for r in rb])),
        target_evals_met=bool(ge_b and ge_a / ge_b <= 0.1),
        target_wall_met=bool(w_a and w_b / w_a >= 5.0),
    )


def run_relax_scenario(name, cfg, args, solvers):
    log(f"[{name}] {cfg} load={loadavg()}")
    lat, params, gamma = make_problem(cfg)
    n = args.events if args.events else cfg["events"]
    out = dict(config=dict(cfg, events=n, seed=SEED), loadavg_start=loadavg())
    ref, warm, ref_trU, ref_E = reference(
        lat, params, gamma, n, args.gtol, args.maxiter, args.reference_solver
    )
    out["reference"] = ref
    log(f"  reference: {ref['events']} events, {ref['wall_s']:.1f} s")
    n = ref["events"]
    # The default (reference) solver on event 0: which rows reproduce it there exactly.
    _, info0 = block(
        jc.relax(
            lat,
            warm[0]["u0"],
            warm[0]["phi"],
            warm[0]["p"],
            params,
            solver=args.reference_solver,
            gtol=args.gtol,
            maxiter=args.maxiter,
        )
    )
    auto0 = info_np(info0)
    results = {}
    # The default solver always gets its own row (it may be a composite that matches another
    # solver only on some events); it runs first.
    default = args.reference_solver
    if default not in solvers and not args.no_default_row:
        solvers = [default] + list(solvers)
    for s in solvers:
        slow = s in args.slow_solvers
        idx = even_subset(n, args.max_events_slow) if slow else list(range(n))
        note = "all" if len(idx) == n else f"{len(idx)} of {n} evenly spaced"
        log(f"  {s}: {len(idx)} events ... load={loadavg()}")
        t0 = time.perf_counter()
        try:
            rows, comp, trunc = bench_solver(
                lat,
                params,
                s,
                warm,
                ref_trU,
                ref_E,
                idx,
                args.gtol,
                args.maxiter,
                args.solver_budget,
            )
        except Exception as e:  # a solver under development must not kill the run
            traceback.print_exc()
            results[s] = dict({c: None for c in SOLVER_COLUMNS}, error=repr(e), per_event=[])
            continue
        r = summarize(rows, comp, note, trunc)
        r["bench_wall_s"] = time.perf_counter() - t0
        r["per_event"] = rows
        results[s] = r
        log(
            f"    evals med {r['grad_evals_median']}, wall med {r['wall_ms_median']:.2f} ms, "
            f"conv {r['converged_fraction']:.3f}, acc {r['accuracy_max_dtrU']}, "
            f"compile {comp:.1f} s, total {r['bench_wall_s']:.1f} s"
        )
    out["default_event0_matches"] = [
        n_ for n_ in results if n_ != default and default_solver_name({n_: results[n_]}, auto0)
    ]
    if default not in results:
        default = default_solver_name(results, auto0)
    out["default_solver"] = default
    out["solvers"] = results
    out["ratios_vs_jaxopt_lbfgs"] = ratios(results, default) if default else None
    out["loadavg_end"] = loadavg()
    return out


# ------------------------------------------------------------------------------------------
# S4: batches
# ------------------------------------------------------------------------------------------


def run_batch_scenario(name, cfg, args):
    log(f"[{name}] {cfg} load={loadavg()}")
    lat, params, _ = make_problem(cfg)
    n = args.events if args.events else cfg["events"]
    B = cfg["batch"]
    gammas = jnp.stack([jc.random_gamma(s, lat, params.dgamma) for s in range(B)])
    kw = dict(gtol=args.gtol, maxiter=args.maxiter, progress=False)
    out = dict(config=dict(cfg, events=n, seeds=list(range(B))), loadavg_start=loadavg())
    results = {}
    for s in args.s4_solvers:
        log(f"  {s}: batch of {B}, {n} events ... load={loadavg()}")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                t0 = time.perf_counter()
                jc.simulate_batch(lat, gammas, params, max_events=1, solver=s, **kw)
                t_warm = time.perf_counter() - t0
                t0 = time.perf_counter()
                runs = jc.simulate_batch(lat, gammas, params, max_events=n, solver=s, **kw)
                wall = time.perf_counter() - t0
                t0 = time.perf_counter()
                jc.simulate(lat, gammas[0], params, max_events=1, solver=s, **kw)
                t_warm1 = time.perf_counter() - t0
                t0 = time.perf_counter()
                one = jc.simulate(lat, gammas[0], params, max_events=n, solver=s, **kw)
                wall1 = time.perf_counter() - t0
        except Exception as e:
            traceback.print_exc()
            results[s] = dict({c: None for c in S4_COLUMNS}, error=repr(e))
            continue
        tot = sum(r.n_events for r in runs)
        conv = np.concatenate(
            [np.asarray(r.events.converged) & np.asarray(r.events.p_steps_converged) for r in runs]
        )
        ge = np.concatenate([np.asarray(r.events.grad_evals) for r in runs])
        eps1 = one.n_events / wall1 if wall1 > 0 else None
        r = dict(
            lanes=B,
            events_total=tot,
            wall_s=wall,
            events_per_s=tot / wall if wall > 0 else None,
            # the max_events=1 warm-up run: compile plus one event
            compile_s=max(t_warm - wall / max(n, 1), 0.0),
            single_lane_events_per_s=eps1,
            single_lane_compile_s=max(t_warm1 - wall1 / max(n, 1), 0.0),
            batch_speedup=(tot / wall) / eps1 if eps1 and wall > 0 else None,
            converged_fraction=float(np.mean(conv)) if conv.size else None,
            grad_evals_median=stat(ge, np.median),
            stop_reasons=sorted({r.stop_reason for r in runs}),
            error=None,
        )
        results[s] = r
        log(
            f"    {tot} events in {wall:.1f} s = {r['events_per_s']:.2f} ev/s "
            f"(single lane {eps1:.2f} ev/s), conv {r['converged_fraction']}"
        )
    out["solvers"] = results
    out["loadavg_end"] = loadavg()
    return out


# ------------------------------------------------------------------------------------------
# energy + gradient micro-benchmark
# ------------------------------------------------------------------------------------------


def copy_bandwidth(nbytes, reps):
    """Bytes per second of ``np.copyto`` (read + write counted) on arrays of ``nbytes``."""
    src = np.random.default_rng(0).random(max(nbytes // 8, 1))
    dst = np.empty_like(src)
    np.copyto(dst, src)
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        np.copyto(dst, src)
        ts.append(time.perf_counter() - t)
    return 2 * src.nbytes / float(np.median(ts))


def jax_bandwidth(nbytes, reps):
    """Bytes per second of a jitted ``x + 1`` on the default device (read + write counted)."""
    x = jnp.ones(max(nbytes // 8, 1))
    f = jax.jit(lambda a: a + 1.0)
    block(f(x))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        block(f(x))
        ts.append(time.perf_counter() - t)
    return 2 * x.nbytes / float(np.median(ts))


def micro(args):
    sizes = (8, 12) if args.quick else (40, 80)
    reps = 20 if args.quick else 300
    big = (16 if args.quick else 512) * 2**20
    log(f"[micro] sizes {sizes} load={loadavg()}")
    bw_dram = copy_bandwidth(big, 3 if args.quick else 7)
    bw_jax = jax_bandwidth(big, 3 if args.quick else 7)
    out = dict(
        loadavg_start=loadavg(),
        bandwidth_numpy_copy_GBps=bw_dram / 1e9,
        bandwidth_jax_GBps=bw_jax / 1e9,
        copy_bytes=big,
        sizes={},
    )
    for n in sizes:
        out["sizes"][f"{n}x{n}"] = micro_one(n, args, reps, bw_dram)
        log(f"  {n}x{n}: {out['sizes'][f'{n}x{n}']}")
    out["loadavg_end"] = loadavg()
    return out


def micro_one(n, args, reps, bw_dram):
    """Time one energy+gradient evaluation at ``n x n`` and compare with its traffic bound."""
    lat = jc.TriangularLattice(n, n)
    params = jc.Params(K=1e4, G=1e3, dgamma=1e-3)
    p = 1.007
    rng = np.random.default_rng(0)
    u = np.asarray(analytic.uniaxial_displacement(lat, p, params.K, params.G, params.nu))
    u = u + 1e-5 * rng.standard_normal(u.shape)
    phi = jnp.asarray((rng.random(lat.num_cells) < 0.1).astype(np.float64))
    x = full_to_free(lat, jnp.asarray(u))
    inner = 200 if not args.quick else 10

    def fun(x):
        return jc.mechanical_energy(lat, free_to_full(lat, x), phi, p, params)

    vg = jax.jit(jax.value_and_grad(fun))
    g = jax.jit(jax.grad(fun))

    @jax.jit
    def loop(x):
        # inner evaluations chained through x, as inside a solver's while loop
        def body(_, c):
            x, acc = c
            v, gr = jax.value_and_grad(fun)(x)
            return x - 1e-14 * gr, acc + v

        return jax.lax.fori_loop(0, inner, body, (x, 0.0))

    def timeit(f, r):
        block(f(x))
        ts = []
        for _ in range(r):
            t = time.perf_counter()
            block(f(x))
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))

    t_vg = timeit(vg, reps)
    t_g = timeit(g, reps)
    t_loop = timeit(loop, max(reps // 20, 3)) / inner
    N, M = lat.num_vertices, lat.num_cells
    isz = np.dtype(lat.cells.dtype).itemsize
    fsz = 8
    nbytes = dict(
        u=2 * N * fsz,
        cells=3 * M * isz,
        shape_gradients=6 * M * fsz,
        phi=M * fsz,
        grad_out=2 * lat.num_free_vertices * fsz,
    )
    total = sum(nbytes.values())
    bound = total / bw_dram
    # The working set fits in cache at these sizes: also the bound at in-cache copy speed.
    bw_cache = copy_bandwidth(max(total, 4096), 2000 if not args.quick else 50)
    return dict(
        vertices=N,
        cells=M,
        bytes=nbytes,
        bytes_total=total,
        bound_us_dram=bound * 1e6,
        bandwidth_cache_copy_GBps=bw_cache / 1e9,
        bound_us_cache=total / bw_cache * 1e6,
        value_and_grad_us=t_vg * 1e6,
        grad_us=t_g * 1e6,
        in_loop_value_and_grad_us=t_loop * 1e6,
        ratio_dispatch=t_vg / bound,
        ratio_in_loop=t_loop / bound,
        ratio_in_loop_vs_cache=t_loop / (total / bw_cache),
    )


# ------------------------------------------------------------------------------------------
# Fig. 2 run
# ------------------------------------------------------------------------------------------


def fig2(args):
    cfg = dict(FIG2)
    if args.quick:
        cfg.update(nx=12, ny=12)
    log(f"[fig2] {cfg} load={loadavg()}")
    lat, params, gamma = make_problem(cfg)
    kw = dict(
        stop_depth=cfg["stop_depth"],
        solver=args.reference_solver,
        gtol=args.gtol,
        maxiter=args.maxiter,
    )
    t0 = time.perf_counter()
    Runner = getattr(jc.invasion, "Runner", None)
    capped = False
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always", RuntimeWarning)
        if Runner is not None:
            runner = Runner(lat, gamma, params, **kw)
            last = time.perf_counter()
            while not runner.finished:
                runner.step()
                now = time.perf_counter()
                if now - last > 30:
                    r = runner.last_record
                    log(
                        f"  fig2: {runner.n_events()} events, {now - t0:.0f} s, "
                        f"X_max {float(np.ravel(r.X_max)[0]):.3f} load={loadavg()}"
                    )
                    last = now
                if args.fig2_max_minutes and now - t0 > 60 * args.fig2_max_minutes:
                    capped = True
                    break
            res = runner.results(interrupted=capped)[0]
        else:
            res = jc.simulate(lat, gamma, params, progress=False, **kw)
    wall = time.perf_counter() - t0
    ev = res.events
    conv = np.asarray(ev.converged) & np.asarray(ev.p_steps_converged)
    out = dict(
        config=dict(cfg, seed=SEED, solver=args.reference_solver, gtol=args.gtol),
        wall_s=wall,
        wall_min=wall / 60,
        events=res.n_events,
        events_per_s=res.n_events / wall if wall > 0 else None,
        stop_reason=res.stop_reason,
        capped_by_fig2_max_minutes=capped,
        X_max_final=float(res.observables.X_max[-1]) if res.n_events else None,
        p_final=float(res.p),
        converged_fraction=float(np.mean(conv)) if conv.size else None,
        grad_evals_per_event_mean=stat(
            np.asarray(ev.grad_evals) + np.asarray(ev.p_step_grad_evals), np.mean
        ),
        warnings=len(w),
        loadavg_end=loadavg(),
    )
    log(f"  fig2: {out}")
    return out


# ------------------------------------------------------------------------------------------
# Markdown
# ------------------------------------------------------------------------------------------


def fm(x, spec=".3g"):
    if x is None:
        return "-"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return format(float(x), spec)


def markdown(res):
    L = []
    m = res["machine"]
    L.append(f"### Run of {res['date']}")
    L.append("")
    L.append(
        f"Machine: {m['cpu']}, {m['cores']} cores, load average {m['loadavg_start']} at start, "
        f"{res.get('loadavg_end')} at end; jax {m['jax']}, jaxlib {m['jaxlib']}, backend "
        f"{m['backend']}, devices {m['devices']}, git {m.get('git')}. "
        f"gtol = {res['gtol']:g}, maxiter = "
        f"{res['maxiter']}. Command: `{res['command']}`"
    )
    L.append("")
    for name, sc in res.get("scenarios", {}).items():
        c = sc["config"]
        if "solvers" in sc and "reference" in sc:
            ref = sc["reference"]
            L.append(
                f"#### {name}: {c['nx']}x{c['ny']}, K={c['K']:g}, G={c['G']:g}, "
                f"dgamma={c['dgamma']:g}, {ref['events']} events (seed {c['seed']})"
            )
            L.append("")
            L.append(
                f"Reference trajectory ({ref['solver']}): {ref['wall_s']:.1f} s for "
                f"{ref['events']} events "
                f"(compile included), p from {fm(ref['p_first'], '.6f')} to "
                f"{fm(ref['p_last'], '.6f')}, converged fraction "
                f"{fm(ref['trajectory_converged_fraction'])}. Reference relaxations at "
                f"{ref['ref_gtol']:g}: converged fraction {fm(ref['ref_converged_fraction'])}, "
                f"median max|grad| {fm(ref['ref_grad_norm_median'])}, max "
                f"{fm(ref['ref_grad_norm_max'])}"
                + (
                    f"; not reached for events {ref['ref_not_converged_events']}"
                    if ref["ref_not_converged_events"]
                    else ""
                )
                + f". Load average {sc['loadavg_start']} -> {sc['loadavg_end']}."
            )
            L.append("")
            L.append(
                "| solver | events | grad evals/event median (mean) | wall ms/event median "
                "(mean) | compile s | max\\|grad\\| median / max | converged | "
                "max\\|dtrU\\| | max\\|dtrU\\| stiff cells | max\\|dE\\| |"
            )
            L.append("|---|---|---|---|---|---|---|---|---|---|")
            for s, r in sc["solvers"].items():
                mark = " (default)" if s == sc.get("default_solver") else ""
                if r.get("error"):
                    L.append(f"| {s}{mark} | error: {r['error'][:80]} ||||||||")
                    continue
                L.append(
                    f"| {s}{mark} | {r['events_run']} ({r['subset']}) | "
                    f"{fm(r['grad_evals_median'], '.0f')} ({fm(r['grad_evals_mean'], '.0f')}) | "
                    f"{fm(r['wall_ms_median'])} ({fm(r['wall_ms_mean'])}) | "
                    f"{fm(r['compile_s'], '.1f')} | "
                    f"{fm(r['grad_norm_median'], '.1e')} / {fm(r['grad_norm_max'], '.1e')} | "
                    f"{fm(r['converged_fraction'], '.3f')} | {fm(r['accuracy_max_dtrU'], '.1e')} | "
                    f"{fm(r.get('accuracy_max_dtrU_stiff'), '.1e')} | {fm(r['dE_max'], '.1e')} |"
                )
            q = sc.get("ratios_vs_jaxopt_lbfgs")
            if q:
                L.append("")
                L.append(
                    f"{q['default']} vs {q['baseline']} on the {q['common_events']} events both "
                    f"ran: median grad evals {q['grad_evals_median_default']:.0f} vs "
                    f"{q['grad_evals_median_baseline']:.0f} (ratio {fm(q['grad_evals_ratio'])}, "
                    f"of sums {fm(q['grad_evals_ratio_of_sums'])}; target <= 0.1: "
                    f"{fm(q['target_evals_met'])}); median wall {q['wall_ms_median_default']:.3g} "
                    f"vs {q['wall_ms_median_baseline']:.3g} ms (speedup {fm(q['wall_speedup'])}, "
                    f"of sums {fm(q['wall_speedup_of_sums'])}; target >= 5: "
                    f"{fm(q['target_wall_met'])}); accuracy max|dtrU| {q['accuracy_default']:.1e} "
                    f"vs {q['accuracy_baseline']:.1e} (stiff cells "
                    f"{fm(q['accuracy_stiff_default'], '.1e')} vs "
                    f"{fm(q['accuracy_stiff_baseline'], '.1e')})."
                )
            L.append("")
        elif "solvers" in sc:
            L.append(
                f"#### {name}: batch of {c['batch']} seeds {c['seeds']}, {c['nx']}x{c['ny']}, "
                f"K={c['K']:g}, G={c['G']:g}, {c['events']} events per lane"
            )
            L.append("")
            L.append(
                "| solver | events (all lanes) | wall s | events/s (batch) | events/s (1 lane) | "
                "batch speedup | compile s | converged | grad evals/event median |"
            )
            L.append("|---|---|---|---|---|---|---|---|---|")
            for s, r in sc["solvers"].items():
                if r.get("error"):
                    L.append(f"| {s} | error: {r['error'][:80]} ||||||||")
                    continue
                L.append(
                    f"| {s} | {r['events_total']} | {fm(r['wall_s'], '.1f')} | "
                    f"{fm(r['events_per_s'])} | {fm(r['single_lane_events_per_s'])} | "
                    f"{fm(r['batch_speedup'], '.2f')} | {fm(r['compile_s'], '.1f')} | "
                    f"{fm(r['converged_fraction'], '.3f')} | {fm(r['grad_evals_median'], '.0f')} |"
                )
            L.append(f"\nLoad average {sc['loadavg_start']} -> {sc['loadavg_end']}.\n")
    if "micro" in res:
        mi = res["micro"]
        L.append("#### Energy + gradient evaluation")
        L.append("")
        L.append(
            f"Bandwidth: numpy copy of {mi['copy_bytes'] / 2**20:.0f} MiB "
            f"{mi['bandwidth_numpy_copy_GBps']:.2f} GB/s, jitted x+1 on the device "
            f"{mi['bandwidth_jax_GBps']:.2f} GB/s (read + write counted)."
        )
        L.append("")
        L.append(
            "| lattice | bytes (u + cells + shape grads + phi + grad) | bound us (DRAM) | "
            "value_and_grad us (one call) | grad us (one call) | in-loop us | in-loop / bound "
            "| in-cache bound us | in-loop / in-cache bound |"
        )
        L.append("|---|---|---|---|---|---|---|---|---|")
        for k, s in mi["sizes"].items():
            L.append(
                f"| {k} | {s['bytes_total']} | {s['bound_us_dram']:.2f} | "
                f"{s['value_and_grad_us']:.1f} | {s['grad_us']:.1f} | "
                f"{s['in_loop_value_and_grad_us']:.1f} | {s['ratio_in_loop']:.1f} | "
                f"{s['bound_us_cache']:.2f} | {s['ratio_in_loop_vs_cache']:.1f} |"
            )
        L.append("")
    if "fig2" in res:
        f = res["fig2"]
        c = f["config"]
        L.append("#### Fig. 2 run")
        L.append("")
        L.append(
            f"{c['nx']}x{c['ny']}, K={c['K']:g}, G={c['G']:g}, dgamma={c['dgamma']:g}, stop_depth "
            f"{c['stop_depth']}, solver {c['solver']}, seed {c['seed']}: **{f['events']} events in "
            f"{f['wall_s']:.0f} s ({f['wall_min']:.1f} min, compile included)**, stop reason "
            f"{f['stop_reason']}, X_max {fm(f['X_max_final'])}, converged fraction "
            f"{fm(f['converged_fraction'], '.4f')}, mean grad evals/event incl. pressure steps "
            f"{fm(f['grad_evals_per_event_mean'], '.0f')}, load average at end {f['loadavg_end']}."
        )
        L.append("")
    return "\n".join(L) + "\n"


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------


def jsonable(o):
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, (np.floating, float)):
        return float(o) if np.isfinite(o) else None
    return o


def csv(s):
    return [x for x in s.split(",") if x] if s else []


def main(argv=None):
    solvers_all = [s for s in jc.SOLVERS if s != "auto"]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="S1,S2,S3,S4,micro", help="S1,S2,S3,S4,micro")
    ap.add_argument(
        "--solvers",
        default=",".join(solvers_all),
        help="solvers for S1-S3 (default: jaxcrack.SOLVERS less 'auto')",
    )
    ap.add_argument(
        "--reference-solver",
        default=REFERENCE_SOLVER,
        help="the default solver: reference trajectory, reference relaxations, the default row "
        "and the Fig. 2 run (default 'auto'; the tests use a cheaper-to-compile one)",
    )
    ap.add_argument(
        "--no-default-row",
        action="store_true",
        help="do not add a row for the default solver when --solvers leaves it out",
    )
    ap.add_argument("--s4-solvers", default=",".join(S4_SOLVERS), help="solvers for S4")
    ap.add_argument("--events", type=int, default=None, help="override every scenario's events")
    ap.add_argument("--gtol", type=float, default=jc.DEFAULT_GTOL)
    ap.add_argument("--maxiter", type=int, default=20000, help="per-relaxation iteration cap")
    ap.add_argument("--slow-solvers", default=",".join(SLOW_SOLVERS))
    ap.add_argument(
        "--max-events-slow",
        type=int,
        default=20,
        help="slow solvers run on this many evenly spaced events (0: all)",
    )
    ap.add_argument(
        "--solver-budget",
        type=float,
        default=900.0,
        help="stop a solver's event loop after this many seconds (0: no limit); reported",
    )
    ap.add_argument("--quick", action="store_true", help="tiny sizes, seconds (for the tests)")
    ap.add_argument("--fig2", action="store_true", help="also the full Fig. 2 run")
    ap.add_argument("--fig2-max-minutes", type=float, default=0.0, help="cap (0: none)")
    ap.add_argument("--out", default=None, help="JSON file")
    ap.add_argument("--markdown", default=None, help="append the tables to this Markdown file")
    args = ap.parse_args(argv)
    args.solvers = csv(args.solvers)
    args.s4_solvers = csv(args.s4_solvers)
    args.slow_solvers = csv(args.slow_solvers)
    unknown = [
        s for s in args.solvers + args.s4_solvers + [args.reference_solver] if s not in jc.SOLVERS
    ]
    if unknown:
        ap.error(f"unknown solvers {unknown}; available {list(jc.SOLVERS)}")
    scen = csv(args.scenarios)
    table = QUICK_SCENARIOS if args.quick else SCENARIOS
    bad = [s for s in scen if s not in table and s != "micro"]
    if bad:
        ap.error(f"unknown scenarios {bad}")
    if args.quick and args.maxiter == 20000:
        args.maxiter = 2000

    print("jax.devices():", jax.devices(), flush=True)
    res = dict(
        date=time.strftime("%Y-%m-%d %H:%M:%S"),
        command=" ".join(["scripts/bench_relax.py"] + (argv if argv else sys.argv[1:])),
        machine=machine_info(),
        gtol=args.gtol,
        maxiter=args.maxiter,
        solvers=args.solvers,
        solvers_available=list(jc.SOLVERS),
        slow_solvers=args.slow_solvers,
        max_events_slow=args.max_events_slow,
        quick=args.quick,
        scenarios={},
    )
    t0 = time.perf_counter()
    for s in scen:
        if s == "micro":
            res["micro"] = micro(args)
        elif s == "S4":
            res["scenarios"][s] = run_batch_scenario(s, table[s], args)
        else:
            res["scenarios"][s] = run_relax_scenario(s, table[s], args, args.solvers)
        if args.out:  # write as we go, so a long run leaves partial results
            _write(args.out, res)
    if args.fig2:
        res["fig2"] = fig2(args)
    res["loadavg_end"] = loadavg()
    res["total_wall_s"] = time.perf_counter() - t0
    if args.out:
        _write(args.out, res)
    md = markdown(res)
    print(md)
    if args.markdown:
        with open(args.markdown, "a") as f:
            f.write(md + "\n")
    return res


def _write(path, res):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(jsonable(res), f, indent=1)
    os.replace(tmp, path)


if __name__ == "__main__":
    main()
