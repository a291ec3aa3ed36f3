#!/usr/bin/env python
"""Convergence study for the relaxation tolerance ``gtol`` (results: docs/convergence.md).

The stopping rule of every solver is ``max_n |dJ~/du_n| <= gtol`` (absolute). This script
measures what a given ``gtol`` buys in the quantities the invasion actually uses, the flip
margins ``s_m = p (1 + tr U_m) - gamma_m``, and compares that error with the gaps that decide
each flip.

For each regime ``(K, G)``, lattice size and seed:

0. **Reference run.** ``simulate`` with ``gtol = --ref-gtol`` (default 1e-12) and
   ``snapshot_every=1`` for ``--events`` events.
1. **State errors.** For every reference event ``k`` rebuild the pre-flip state (the previous
   snapshot, scaled to ``p_k`` by ``(p_k/p_prev)^(1/nu)`` and relaxed at the reference gtol at the
   old ``phi``), then relax the post-flip state (new ``phi``, same ``p_k``) from that warm start at
   each test gtol and compare with the reference-gtol relaxation from the same warm start:
   ``max_m |tr U - tr U_ref|`` over all cells and ``max |s_m - s_m_ref|`` over interface cells,
   plus iterations / gradient evaluations. Interface cells that are *floppy* (dry with
   ``tr U > 1/b``, where ``g = 0`` and the cell has no energy at all, so its displacement is not
   fixed by the minimum) are reported separately. For events preceded by pressure steps the
   pressure-step relaxation (old ``phi``, scaled warm start) is measured the same way
   ("pre-flip" rows).
2. **Decision gaps** of every reference flip, from the reference states:
   ``g_flip = |s|`` of the flipped cell (how far past the threshold it was),
   ``g_rank = |s|_(1) - |s|_(2)`` among the unstable cells (when there are two or more), and
   ``g_stab`` = the smallest distance to instability over interface cells at the last quiet state
   (``p_k - dp``, old ``phi``) when the flip followed pressure steps. The decision gap is the
   smallest of the three: an error in ``s`` larger than that could change the flip or its ``p``.
3. **Flip sequences.** ``simulate`` at each test gtol for the same number of events; the first
   event whose ``(cell, p_index)`` differs from the reference, the margin errors of the run's own
   post-flip states against the reference snapshots and of the flipped cell's margin, and the
   cost (gradient evaluations per event: the post-flip relaxation alone, and including the
   pressure steps).

All of parts 0-3 use ``--solver``. The default is ``"plbfgs"``: the package default ``"auto"`` runs
exactly ``plbfgs`` for its first ``RelaxOptions.auto_switch`` (1000) iterations and only then
switches to Newton, and every relaxation of this study converges in well under 1000 iterations, so
``auto`` gives the same numbers (checked with ``--quick --solver auto``), while its host-side
Newton branch makes compilation about twice as slow.
Pass ``--solver auto`` to study the default itself.

4. **Solver floors** (first regime/size/seed; ``--no-floors`` skips it): each solver run with
   an unreachable gtol (1e-16, capped iterations) on a few reference states; the smallest
   ``max|grad|`` it reaches, and whether it reaches 1e-9 / 1e-10 / 1e-12.

Usage::

    .venv/bin/python scripts/convergence_study.py            # full study (~6-7 CPU-minutes)
    .venv/bin/python scripts/convergence_study.py --quick    # smoke version, 16x16 (~2.5 CPU-min)
    .venv/bin/python scripts/convergence_study.py --solver lbfgs
    .venv/bin/python scripts/convergence_study.py --json out.json

Tables are printed as Markdown on stdout.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import jaxlib  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import analytic  # noqa: E402
from jaxcrack.flip_rule import interface_masks  # noqa: E402

REGIMES = {"A": (1e4, 1e3), "B": (1e5, 2e4)}
DGAMMA = 1e-3
TEST_GTOLS = (1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11)
FLOOR_SOLVERS = ("lbfgs", "jaxopt-lbfgs", "optax-lbfgs")
STUDY_SOLVER = "plbfgs"  # set from --solver in main()


def fmt(x, spec=".2e"):
    if x is None:
        return "-"
    if isinstance(x, float) and not np.isfinite(x):
        return "inf" if x > 0 else "nan"
    return format(x, spec)


# ------------------------------------------------------------------------------------------
# reference run and the reconstructed pre-flip states
# ------------------------------------------------------------------------------------------


def relax(lat, u0, phi, p, params, gtol, solver=None, maxiter=None):
    solver = solver or STUDY_SOLVER
    u, info = jc.relax(lat, u0, phi, p, params, solver=solver, gtol=gtol, maxiter=maxiter)
    return np.asarray(u), jax.tree_util.tree_map(lambda x: np.asarray(x).item(), info)


def initial_u(lat, params, ref, gtol_ref):
    """The start state of the reference run (onset index, all wet), relaxed at gtol_ref."""
    p0 = ref.onset_index * float(params.dp)
    u = analytic.uniaxial_displacement(lat, p0, float(params.K), float(params.G), params.nu)
    u, _ = relax(lat, u, np.zeros(lat.num_cells), p0, params, gtol_ref)
    return u, p0


def scaled(u, p_new, p_old, nu):
    return u * (p_new / p_old) ** (1.0 / nu) if p_old > 0 else u


def reference_states(lat, gamma, params, ref, gtol_ref):
    """Per event k: pre-flip state, post-flip reference, quiet state and decision gaps."""
    ev = ref.events
    dp = float(params.dp)
    nu = params.nu
    u_prev, p_prev = initial_u(lat, params, ref, gtol_ref)
    k_prev = ref.onset_index
    phi_prev = np.zeros(lat.num_cells)
    out = []
    for k in range(ref.n_events):
        snap = ref.snapshots[k]
        assert snap.event == k + 1
        pk, kk, cell = float(ev.p[k]), int(ev.p_index[k]), int(ev.cell[k])
        warm_pre = scaled(u_prev, pk, p_prev, nu)
        if kk > k_prev:
            u_pre, _ = relax(lat, warm_pre, phi_prev, pk, params, gtol_ref)
        else:
            u_pre = u_prev
        # decision gaps at the pre-flip state
        s = np.asarray(jc.margins(lat, u_pre, pk, gamma))
        wif, dif = (np.asarray(a) for a in interface_masks(lat, phi_prev))
        unstable = (wif & (s >= 0)) | (dif & (s < 0))
        score = np.where(unstable, np.abs(s), -1.0)
        top = int(np.argmax(score))
        srt = np.sort(np.abs(s[unstable]))[::-1]
        g_flip = float(abs(s[cell]))
        g_rank = float(srt[0] - srt[1]) if srt.size > 1 else np.inf
        g_stab = np.inf
        if kk > k_prev:
            if kk - 1 > k_prev:
                uq, _ = relax(
                    lat, scaled(u_prev, pk - dp, p_prev, nu), phi_prev, pk - dp, params, gtol_ref
                )
            else:
                uq = u_prev
            sq = np.asarray(jc.margins(lat, uq, pk - dp, gamma))
            dist = np.where(wif, -sq, np.where(dif, sq, np.inf))
            g_stab = float(np.min(dist))
        phi_k = np.asarray(snap.phi)
        u_post_ref, _ = relax(lat, u_pre, phi_k, pk, params, gtol_ref)
        tr_snap = np.asarray(jc.volumetric_strain(lat, snap.u))
        tr_post = np.asarray(jc.volumetric_strain(lat, u_post_ref))
        floppy = (phi_k > 0.5) & (tr_post > 1.0 / params.b)
        dif_k = np.asarray(interface_masks(lat, phi_k)[1])
        s_post = np.asarray(jc.margins(lat, u_post_ref, pk, gamma))
        out.append(
            dict(
                k=k,
                p=pk,
                cell=cell,
                p_steps=kk - k_prev,
                consistent=bool(top == cell and unstable[cell]),
                recon_err=float(np.max(np.abs(tr_post - tr_snap))),
                recon_err_stiff=float(np.max(np.abs(tr_post - tr_snap)[~floppy])),
                n_floppy=int(floppy.sum()),
                floppy_dist=float(np.min(s_post[floppy & dif_k], initial=np.inf)),
                g_flip=g_flip,
                g_rank=g_rank,
                g_stab=g_stab,
                gap=min(g_flip, g_rank, g_stab),
                n_unstable=int(unstable.sum()),
                u_prev=u_prev,
                p_prev=p_prev,
                phi_prev=phi_prev,
                warm_pre=warm_pre,
                u_pre=u_pre,
                phi_k=phi_k,
                u_post_ref=u_post_ref,
            )
        )
        u_prev, p_prev, k_prev, phi_prev = np.asarray(snap.u), pk, kk, phi_k
    return out


def margin_errors(lat, u, u_ref, phi, p, gamma, b):
    """Errors of ``u`` against ``u_ref`` at fixed ``phi``, ``p``.

    ``err_tr``: max over all cells of ``|tr U - tr U_ref|``; ``err_s``: max ``|s_m - s_m_ref|`` over
    interface cells that are not *floppy*; ``err_s_floppy``: the same over floppy interface
    cells. A floppy cell is dry with ``tr U_ref > 1/b``: there ``g = 0``, the cell carries no energy
    at all and its displacements are not determined by the minimum (DESIGN.md section 3).
    """
    tr = np.asarray(jc.volumetric_strain(lat, u))
    tr_ref = np.asarray(jc.volumetric_strain(lat, u_ref))
    ds = np.abs(p * (tr - tr_ref))  # s = p (1 + tr U) - gamma
    iface = np.any(np.stack([np.asarray(a) for a in interface_masks(lat, phi)]), 0)
    floppy = (np.asarray(phi) > 0.5) & (tr_ref > 1.0 / b)
    return dict(
        err_tr=float(np.max(np.abs(tr - tr_ref))),
        err_s=float(np.max(ds[iface & ~floppy], initial=0.0)),
        err_s_floppy=float(np.max(ds[iface & floppy], initial=0.0)),
    )


def state_errors(lat, gamma, params, states, gtols):
    """Part 1: errors and cost of relaxations at each gtol against the reference states."""
    rows = []
    for st in states:
        pk = st["p"]
        for g in gtols:
            jobs = [("post", st["u_pre"], st["phi_k"], st["u_post_ref"])]
            if st["p_steps"] > 0:
                jobs.append(("pre", st["warm_pre"], st["phi_prev"], st["u_pre"]))
            for kind, u0, phi, u_ref in jobs:
                u, info = relax(lat, u0, phi, pk, params, g)
                rows.append(
                    dict(
                        kind=kind,
                        k=st["k"],
                        gtol=g,
                        **margin_errors(lat, u, u_ref, phi, pk, gamma, params.b),
                        iterations=int(info.iterations),
                        grad_evals=int(info.grad_evals),
                        grad_norm=float(info.grad_norm),
                        converged=bool(info.converged),
                    )
                )
    return rows


def run_errors(lat, gamma, params, ref, r, n_match):
    """Part 3: margin errors of a run's post-flip states against the reference run's."""
    out = dict(err_tr=0.0, err_s=0.0, err_s_floppy=0.0)
    for k in range(n_match):
        a, b = r.snapshots[k], ref.snapshots[k]
        e = margin_errors(lat, a.u, b.u, b.phi, b.p, gamma, params.b)
        out = {key: max(out[key], e[key]) for key in out}
    return out


def run_sim(lat, gamma, params, n_events, gtol, solver=None, snapshots=False):
    solver = solver or STUDY_SOLVER
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always", RuntimeWarning)
        r = jc.simulate(
            lat,
            gamma,
            params,
            max_events=n_events,
            solver=solver,
            gtol=gtol,
            snapshot_every=1 if snapshots else None,
            progress=False,
        )
    return r, time.perf_counter() - t, len(w)


def first_difference(ref, r):
    n = min(ref.n_events, r.n_events)
    a = np.stack([ref.events.cell[:n], ref.events.p_index[:n]], 1)
    b = np.stack([r.events.cell[:n], r.events.p_index[:n]], 1)
    bad = np.nonzero(np.any(a != b, axis=1))[0]
    if bad.size:
        return int(bad[0])
    if r.n_events != ref.n_events:
        return n
    return None


# ------------------------------------------------------------------------------------------
# solver floors
# ------------------------------------------------------------------------------------------


def floors(lat, gamma, params, states, solvers, maxiter, picks):
    rows = []
    for solver in solvers:
        for i in picks:
            st = states[i]
            t = time.perf_counter()
            _, info = relax(lat, st["u_pre"], st["phi_k"], st["p"], params, 1e-16, solver, maxiter)
            dt = time.perf_counter() - t
            rows.append(
                dict(
                    solver=solver,
                    k=st["k"],
                    floor=float(info.grad_norm),
                    iterations=int(info.iterations),
                    grad_evals=int(info.grad_evals),
                    seconds=dt,
                )
            )
            for g in (1e-9, 1e-10, 1e-12):
                _, inf2 = relax(lat, st["u_pre"], st["phi_k"], st["p"], params, g, solver, maxiter)
                rows[-1][f"conv_{g:.0e}"] = bool(inf2.converged)
                rows[-1][f"ge_{g:.0e}"] = int(inf2.grad_evals)
            print(
                f"    floor {solver:13s} event {st['k']:3d}: max|grad| {info.grad_norm:.2e} "
                f"after {info.iterations} it / {info.grad_evals} grad evals ({dt:.1f}s)",
                flush=True,
            )
    return rows


# ------------------------------------------------------------------------------------------
# driver and tables
# ------------------------------------------------------------------------------------------


def _git_state():
    try:
        run = functools.partial(subprocess.run, capture_output=True, text=True, timeout=10)
        head = run(["git", "rev-parse", "--short", "HEAD"]).stdout.strip()
        dirty = run(["git", "status", "--porcelain", "src"]).stdout.strip()
        return head + (" + uncommitted changes in src/" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="small smoke run: 16x16, 12 events (~2.5 CPU-min)"
    )
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="lattice sizes n (n x n)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None)
    ap.add_argument("--regimes", nargs="+", default=list(REGIMES), choices=list(REGIMES))
    ap.add_argument("--events", type=int, default=None, help="events per run")
    ap.add_argument("--ref-gtol", type=float, default=1e-12)
    ap.add_argument("--gtols", type=float, nargs="+", default=list(TEST_GTOLS))
    ap.add_argument("--solver", default="plbfgs", choices=jc.SOLVERS, help="solver of parts 0-3")
    ap.add_argument("--floor-solvers", nargs="+", default=None, choices=jc.SOLVERS)
    ap.add_argument("--no-floors", action="store_true", help="skip the solver-floor part")
    ap.add_argument("--floor-maxiter", type=int, default=None)
    ap.add_argument("--json", default=None, help="write all raw numbers to this file")
    a = ap.parse_args(argv)
    global STUDY_SOLVER
    STUDY_SOLVER = a.solver
    if a.floor_solvers is None:
        a.floor_solvers = list(dict.fromkeys([a.solver, *FLOOR_SOLVERS]))
    if a.quick:
        sizes = a.sizes or [16]
        seeds = a.seeds or [0, 1]
        n_events = a.events or 12
        floor_maxiter = a.floor_maxiter or 1500
        floor_picks = 2
    else:
        sizes = a.sizes or [16, 24]
        seeds = a.seeds or [0, 1]
        n_events = a.events or 40
        floor_maxiter = a.floor_maxiter or 4000
        floor_picks = 3
    gtols = sorted(a.gtols, reverse=True)

    t_start = time.perf_counter()
    env = dict(
        jax=jax.__version__,
        jaxlib=jaxlib.__version__,
        numpy=np.__version__,
        jaxcrack=jc.__version__,
        backend=jax.default_backend(),
        devices=str(jax.devices()),
        cpu=platform.processor() or platform.machine(),
        python=platform.python_version(),
        git=_git_state(),
    )
    print(f"# convergence study  {env}")
    print(
        f"# sizes {sizes} seeds {seeds} regimes {a.regimes} events {n_events} "
        f"ref gtol {a.ref_gtol:g} test gtols {gtols} solver {a.solver}",
        flush=True,
    )

    cases = []
    floor_rows = []
    for reg in a.regimes:
        K, G = REGIMES[reg]
        params = jc.Params(K, G, DGAMMA)
        for n in sizes:
            lat = jc.TriangularLattice(n, n)
            for seed in seeds:
                gamma = np.asarray(jc.random_gamma(seed, lat, DGAMMA))
                tag = f"{reg} K={K:g} G={G:g} {n}x{n} seed {seed}"
                ref, t_ref, nw = run_sim(lat, gamma, params, n_events, a.ref_gtol, snapshots=True)
                ev = ref.events
                print(
                    f"## {tag}: reference {ref.n_events} events in {t_ref:.1f}s, all converged "
                    f"{ref.all_converged}, max grad_norm {ev.grad_norm.max():.2e}, "
                    f"warnings {nw}",
                    flush=True,
                )
                t = time.perf_counter()
                states = reference_states(lat, gamma, params, ref, a.ref_gtol)
                rows = state_errors(lat, gamma, params, states, gtols)
                print(f"   part 1 in {time.perf_counter() - t:.1f}s", flush=True)
                seq = []
                for g in gtols:
                    r, dt, nw = run_sim(lat, gamma, params, n_events, g, snapshots=True)
                    e = r.events
                    fd = first_difference(ref, r)
                    m = min(r.n_events, ref.n_events) if fd is None else fd
                    rerr = run_errors(lat, gamma, params, ref, r, m)
                    seq.append(
                        dict(
                            gtol=g,
                            first_diff=fd,
                            run_err_s=rerr["err_s"],
                            run_err_s_floppy=rerr["err_s_floppy"],
                            dmargin=float(
                                np.max(np.abs(e.margin[:m] - ev.margin[:m]), initial=0.0)
                            ),
                            n_events=r.n_events,
                            all_converged=r.all_converged,
                            warnings=nw,
                            med_ge=float(np.median(e.grad_evals)),
                            med_ge_total=float(np.median(e.grad_evals + e.p_step_grad_evals)),
                            sum_ge_total=int(np.sum(e.grad_evals + e.p_step_grad_evals)),
                            seconds=dt,
                        )
                    )
                e = ev
                seq.append(
                    dict(
                        gtol=a.ref_gtol,
                        first_diff=None,
                        run_err_s=0.0,
                        run_err_s_floppy=0.0,
                        dmargin=0.0,
                        n_events=ref.n_events,
                        all_converged=ref.all_converged,
                        warnings=0,
                        med_ge=float(np.median(e.grad_evals)),
                        med_ge_total=float(np.median(e.grad_evals + e.p_step_grad_evals)),
                        sum_ge_total=int(np.sum(e.grad_evals + e.p_step_grad_evals)),
                        seconds=t_ref,
                    )
                )
                gaps = [
                    {k: v for k, v in s.items() if not isinstance(v, np.ndarray)} for s in states
                ]
                case = dict(
                    regime=reg, K=K, G=G, n=n, seed=seed, gaps=gaps, errors=rows, sequences=seq
                )
                cases.append(case)
                print_case(case)
                if not a.no_floors and reg == a.regimes[0] and n == sizes[0] and seed == seeds[0]:
                    picks = sorted({0, len(states) // 2, len(states) - 1})[:floor_picks]
                    floor_rows = floors(
                        lat,
                        gamma,
                        params,
                        states,
                        a.floor_solvers,
                        floor_maxiter,
                        picks,
                    )
                    floor_meta = dict(regime=reg, n=n, seed=seed, maxiter=floor_maxiter)
    print_summary(cases, gtols, a.ref_gtol)
    if floor_rows:
        print_floors(floor_rows, floor_meta)
    total = time.perf_counter() - t_start
    print(f"\ntotal wall time {total:.0f}s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                dict(env=env, args=vars(a), cases=cases, floors=floor_rows, seconds=total),
                f,
                indent=1,
                default=float,
            )


def print_case(case):
    gaps = case["gaps"]
    bad = [g["k"] for g in gaps if not g["consistent"]]
    dg = np.array([g["gap"] for g in gaps])
    print(
        f"   reconstruction: flip rule reproduced at all events: {not bad} {bad}; "
        f"max |trU(recon) - trU(snapshot)| = {max(g['recon_err'] for g in gaps):.1e} "
        f"(non-floppy cells {max(g['recon_err_stiff'] for g in gaps):.1e})"
    )
    print(f"   decision gap: min {dg.min():.2e} median {np.median(dg):.2e}")
    for s in case["sequences"]:
        print(
            f"   gtol {s['gtol']:.0e}: first diff {s['first_diff']}, events {s['n_events']}, "
            f"err s {s['run_err_s']:.1e} (floppy {s['run_err_s_floppy']:.1e}), "
            f"flipped-cell margin err {s['dmargin']:.1e}, conv {s['all_converged']}, "
            f"median grad evals {s['med_ge']:.0f} (with p steps {s['med_ge_total']:.0f}), "
            f"{s['seconds']:.1f}s",
            flush=True,
        )


def _name(c):
    return f"{c['regime']} {c['n']}x{c['n']} s{c['seed']}"


def print_summary(cases, gtols, ref_gtol):
    print("\n## Part 1: error of one relaxation at gtol vs the reference (max over events)\n")
    print(
        "err s = max |s_m - s_m_ref| over interface cells that are not floppy (dry with "
        "tr U > 1/b); floppy = the same over floppy interface cells; pre-flip = the "
        "pressure-step relaxation (non-floppy interface cells)."
    )
    for reg in sorted({c["regime"] for c in cases}):
        for n in sorted({c["n"] for c in cases}):
            cs = [c for c in cases if c["regime"] == reg and c["n"] == n]
            if not cs:
                continue
            K, G = cs[0]["K"], cs[0]["G"]
            print(
                f"\n### regime {reg} (K={K:g}, G={G:g}), {n}x{n}, seeds "
                f"{[c['seed'] for c in cs]}, {sum(len(c['gaps']) for c in cs)} events\n"
            )
            print(
                "| gtol | max err tr U (all cells) | max err s | median err s | max err s / gtol "
                "| max err s floppy | max err s pre-flip | median it | median grad evals "
                "| max grad evals | non-converged |"
            )
            print("|---" * 11 + "|")
            for g in gtols:
                here = [r for c in cs for r in c["errors"] if r["gtol"] == g]
                post = [r for r in here if r["kind"] == "post"]
                pre = [r for r in here if r["kind"] == "pre"]
                es = max(r["err_s"] for r in post)
                print(
                    f"| {g:.0e} | {max(r['err_tr'] for r in post):.2e} | {es:.2e} "
                    f"| {np.median([r['err_s'] for r in post]):.2e} | {es / g:.2f} "
                    f"| {max(r['err_s_floppy'] for r in post):.2e} "
                    f"| {fmt(max((r['err_s'] for r in pre), default=None))} "
                    f"| {np.median([r['iterations'] for r in post]):.0f} "
                    f"| {np.median([r['grad_evals'] for r in post]):.0f} "
                    f"| {max(r['grad_evals'] for r in post)} "
                    f"| {sum(not r['converged'] for r in post + pre)} |"
                )
    print("\n## Part 2: decision gaps of the reference flips\n")
    print(
        "| case | events | p-step events | min g_flip | min g_rank | min g_stab | min gap "
        "| min gap (avalanche events) | median gap | min s of floppy dry interface cells "
        "| recon err tr U all / non-floppy |"
    )
    print("|---" * 11 + "|")
    for c in cases:
        gs = c["gaps"]
        print(
            f"| {_name(c)} | {len(gs)} | {sum(g['p_steps'] > 0 for g in gs)} "
            f"| {min(g['g_flip'] for g in gs):.2e} | {fmt(min(g['g_rank'] for g in gs))} "
            f"| {fmt(min(g['g_stab'] for g in gs))} | {min(g['gap'] for g in gs):.2e} "
            f"| {fmt(min((g['gap'] for g in gs if g['p_steps'] == 0), default=None))} "
            f"| {np.median([g['gap'] for g in gs]):.2e} "
            f"| {fmt(min(g['floppy_dist'] for g in gs))} "
            f"| {max(g['recon_err'] for g in gs):.1e} / "
            f"{max(g['recon_err_stiff'] for g in gs):.1e} |"
        )
    allg = list(gtols) + [ref_gtol]
    head = "| case | " + " | ".join(f"{g:.0e}" for g in allg) + " |"
    sep = "|---" * (len(allg) + 1) + "|"

    def table(title, cell):
        print(title + "\n")
        print(head)
        print(sep)
        for c in cases:
            d = {s["gtol"]: s for s in c["sequences"]}
            print(f"| {_name(c)} | " + " | ".join(cell(d[g]) for g in allg) + " |")

    table(
        "\n## Part 3: flip sequences vs the reference (first differing event; '-' = identical)",
        lambda s: "-" if s["first_diff"] is None else str(s["first_diff"]),
    )
    table(
        "\nmedian grad evals per event (post-flip relaxation / including pressure steps)",
        lambda s: f"{s['med_ge']:.0f} / {s['med_ge_total']:.0f}",
    )
    table(
        "\nwall time per run in seconds (includes compilation)",
        lambda s: f"{s['seconds']:.1f}",
    )
    print("\n## Safety: smallest decision gap / margin error, per regime (all sizes and seeds)\n")
    print(
        "part-1 err s: max over events of one relaxation from the exact pre-flip state; run err "
        "s: max over the post-flip states of the gtol run vs the reference run (non-floppy "
        "interface cells); flipped: max |s_flip(gtol) - s_flip(ref)|; floppy: run err s over "
        "floppy cells."
    )
    for reg in sorted({c["regime"] for c in cases}):
        cs = [c for c in cases if c["regime"] == reg]
        gmin = min(g["gap"] for c in cs for g in c["gaps"])
        print(f"\n### regime {reg}: smallest decision gap {gmin:.2e}\n")
        print(
            "| gtol | part-1 err s | gap / err | run err s | gap / run err | flipped | floppy "
            "| sequences identical | median grad evals (post / with p steps) |"
        )
        print("|---" * 9 + "|")
        for g in gtols:
            es = max(r["err_s"] for c in cs for r in c["errors"] if r["gtol"] == g)
            ss = [s for c in cs for s in c["sequences"] if s["gtol"] == g]
            rs = max(s["run_err_s"] for s in ss)
            print(
                f"| {g:.0e} | {es:.1e} | {gmin / es:.0f} | {rs:.1e} | {gmin / rs:.0f} "
                f"| {max(s['dmargin'] for s in ss):.1e} "
                f"| {max(s['run_err_s_floppy'] for s in ss):.1e} "
                f"| {sum(s['first_diff'] is None for s in ss)}/{len(ss)} "
                f"| {np.median([s['med_ge'] for s in ss]):.0f} / "
                f"{np.median([s['med_ge_total'] for s in ss]):.0f} |"
            )
    nonconv = [
        (_name(c), s["gtol"]) for c in cases for s in c["sequences"] if not s["all_converged"]
    ]
    print(f"\nruns with a non-converged relaxation: {nonconv or 'none'}")


def print_floors(rows, meta):
    print(
        f"\n## Part 4: solver floors (regime {meta['regime']}, {meta['n']}x{meta['n']}, "
        f"seed {meta['seed']}, gtol 1e-16, maxiter {meta['maxiter']})\n"
    )
    print(
        "| solver | event | smallest max|grad| | iterations | grad evals | reaches 1e-9 "
        "(grad evals) | 1e-10 | 1e-12 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:

        def c(g, r=r):
            return f"{'yes' if r[f'conv_{g:.0e}'] else 'no'} ({r[f'ge_{g:.0e}']})"

        print(
            f"| {r['solver']} | {r['k']} | {r['floor']:.2e} | {r['iterations']} "
            f"| {r['grad_evals']} | {c(1e-9)} | {c(1e-10)} | {c(1e-12)} |"
        )


if __name__ == "__main__":
    main()
