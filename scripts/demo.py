#!/usr/bin/env python
"""Run one drying simulation (Kitsunezaki, PRE 87, 052805 (2013)) and write its figures and data.

Usage (defaults: a 24 x 24 lattice, K = 1e4, G = 1e3, dgamma = 1e-3, stop at X_max = 0.5)::

    python scripts/demo.py --out demo_out

Writes into ``--out``:

- ``snapshot.png/.pdf``: the final state in the style of Fig. 3 (deformation x5, gray scale of
  the volumetric strain, dry cells outlined);
- ``snapshots.png/.pdf``: up to four states along the run;
- ``drying_curves.png/.pdf``: dry fraction and X_max against (p-1)/dgamma (Fig. 2);
- ``delta_x.png/.pdf``: Delta X against X_0 with the fitted alpha' (Fig. 6);
- ``events.csv``: one row per flip;
- ``summary.json``: parameters, stop reason, number of events, wall time, versions.

Exits with status 1 (and a message on stderr) when the run or the output fails, 2 on bad
arguments.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
import warnings
from pathlib import Path

EVENT_COLUMNS = (
    "index",
    "p",
    "(p-1)/dgamma",
    "cell",
    "dry",
    "margin",
    "iterations",
    "grad_evals",
    "grad_norm",
    "converged",
    "dry_fraction",
    "X_max",
    "X_0",
    "X_1",
)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(
        description="Drying invasion on a deformable triangular lattice (jaxcrack demo).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--nx", type=int, default=24, help="vertex rows (depth direction)")
    ap.add_argument("--ny", type=int, default=24, help="vertex columns (periodic direction)")
    ap.add_argument("--K", type=float, default=1e4, help="scaled bulk coefficient K~")
    ap.add_argument("--G", type=float, default=1e3, help="scaled rigidity G~")
    ap.add_argument("--dgamma", type=float, default=1e-3, help="disorder half-width of gamma")
    ap.add_argument("--seed", type=int, default=0, help="seed of the gamma disorder")
    ap.add_argument(
        "--stop-depth", type=float, default=0.5, help="stop once X_max reaches this (of H)"
    )
    ap.add_argument("--max-events", type=int, default=2000, help="cap on the number of flips")
    ap.add_argument(
        "--snapshot-every",
        type=int,
        default=None,
        help="keep a snapshot every this many events (default: about four along a crack)",
    )
    ap.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar (default: when stderr is a terminal)",
    )
    ap.add_argument("--out", default="demo_out", help="output folder")
    args = ap.parse_args(argv)
    if args.max_events < 1:
        ap.error(f"--max-events must be >= 1, got {args.max_events}")
    if args.snapshot_every is not None and args.snapshot_every < 1:
        ap.error(f"--snapshot-every must be >= 1, got {args.snapshot_every}")
    if not 0.0 < args.stop_depth <= 1.0:
        ap.error(f"--stop-depth must be in (0, 1], got {args.stop_depth}")
    return args


def default_snapshot_every(nx: int, stop_depth: float, max_events: int) -> int:
    """About four snapshots along a straight crack to ``stop_depth`` (2 cells per row)."""
    expected = max(1.0, 2.0 * (nx - 1) * stop_depth)
    return max(1, int(min(expected, max_events) // 4))


def write_events_csv(path: Path, result) -> None:
    ev, obs = result.events, result.observables
    dgamma = float(result.params.dgamma)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(EVENT_COLUMNS)
        for k in range(result.n_events):
            p = float(ev.p[k])
            w.writerow(
                [
                    k,
                    repr(p),
                    repr((p - 1.0) / dgamma),
                    int(ev.cell[k]),
                    int(ev.dry[k]),
                    repr(float(ev.margin[k])),
                    int(ev.iterations[k]),
                    int(ev.grad_evals[k]),
                    repr(float(ev.grad_norm[k])),
                    int(bool(ev.converged[k])),
                    repr(float(obs.dry_fraction[k])),
                    repr(float(obs.X_max[k])),
                    repr(float(obs.X_0[k])),
                    repr(float(obs.X_1[k])),
                ]
            )


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    import numpy as np

    import jaxcrack
    from jaxcrack import plot

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    snap_every = args.snapshot_every or default_snapshot_every(
        args.nx, args.stop_depth, args.max_events
    )

    t0 = time.perf_counter()
    lattice = jaxcrack.TriangularLattice(args.nx, args.ny)
    params = jaxcrack.Params(args.K, args.G, args.dgamma)
    gamma = jaxcrack.random_gamma(args.seed, lattice, args.dgamma)
    print(
        f"jaxcrack demo: {args.nx} x {args.ny} lattice ({lattice.num_cells} cells), "
        f"K={args.K:g}, G={args.G:g}, dgamma={args.dgamma:g}, seed={args.seed}, "
        f"stop at X_max >= {args.stop_depth:g} or {args.max_events} events",
        flush=True,
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        result = jaxcrack.simulate(
            lattice,
            gamma,
            params,
            stop_depth=args.stop_depth,
            max_events=args.max_events,
            snapshot_every=snap_every,
            progress=args.progress,
        )
    n_warn = sum(issubclass(w.category, RuntimeWarning) for w in caught)
    for w in caught[:5]:
        print(f"warning: {w.message}", file=sys.stderr)
    if len(caught) > 5:
        print(f"warning: ... and {len(caught) - 5} more", file=sys.stderr)
    t_sim = time.perf_counter() - t0
    print(
        f"simulated {result.n_events} events in {t_sim:.1f} s, stop reason: {result.stop_reason}, "
        f"final (p-1)/dgamma = {(result.p - 1) / args.dgamma:.3f}",
        flush=True,
    )

    t1 = time.perf_counter()
    written = []
    final = result.snapshots[-1]
    fig = plot.plot_snapshot(lattice, final.u, final.phi, final.p, params)
    written += plot.save_figure(fig, out / "snapshot")

    written += _snapshot_series(plot, result, out / "snapshots")
    written += plot.save_figure(plot.plot_drying_curves(result), out / "drying_curves")
    written += plot.save_figure(plot.plot_delta_x(result), out / "delta_x")

    csv_path = out / "events.csv"
    write_events_csv(csv_path, result)
    written.append(csv_path)

    X0 = np.asarray(result.observables.X_0)
    DX = np.asarray(jaxcrack.delta_x(X0, np.asarray(result.observables.X_1)))
    try:
        alpha, alpha_err = jaxcrack.alpha_prime(X0, DX, x0_max=1.0)
    except ValueError:
        alpha, alpha_err = float("nan"), float("nan")
    t_plot = time.perf_counter() - t1

    obs = result.observables
    last = (lambda a: float(a[-1])) if result.n_events else (lambda a: 0.0)
    summary = {
        "parameters": {
            "nx": args.nx,
            "ny": args.ny,
            "K": float(params.K),
            "G": float(params.G),
            "dgamma": float(params.dgamma),
            "nu": float(params.nu),
            "b": float(params.b),
            "dp": float(params.dp),
            "seed": args.seed,
            "stop_depth": args.stop_depth,
            "max_events": args.max_events,
            "snapshot_every": snap_every,
            "solver": result.solver,
            "gtol": result.gtol,
        },
        "stop_reason": result.stop_reason,
        "n_events": result.n_events,
        "all_converged": result.all_converged,
        "n_nonconvergence_warnings": n_warn,
        "onset_index": result.onset_index,
        "p_onset_start": result.onset_index * float(params.dp),
        "p_final": result.p,
        "p_final_reduced": (result.p - 1.0) / float(params.dgamma),
        "final": {
            "dry_fraction": last(obs.dry_fraction),
            "X_max": last(obs.X_max),
            "X_0": last(obs.X_0),
            "X_1": last(obs.X_1),
        },
        "alpha_prime": {
            "value": _finite_or_none(alpha),
            "stderr": _finite_or_none(alpha_err),
            "x0_max": 1.0,
            "moments": "area-weighted (X_0 = mean dry depth)",
        },
        "wall_time_s": {
            "simulate": t_sim,
            "plots_and_files": t_plot,
            "total": time.perf_counter() - t0,
        },
        "versions": result.versions,
        "events_csv_columns": list(EVENT_COLUMNS),
    }
    summary_path = out / "summary.json"
    summary["files"] = [p.name for p in written] + [summary_path.name]
    with open(summary_path, "w") as fh:
        json.dump(summary, fh, indent=2)
    written.append(summary_path)

    print(f"wrote {len(written)} files to {out.resolve()}:")
    for p in written:
        print(f"  {p}")
    return 0


def _snapshot_series(plot, result, base):
    """Up to four snapshots of the run side by side (the last one is the final state)."""
    import numpy as np
    from matplotlib.figure import Figure

    snaps = result.snapshots
    pick = np.unique(np.linspace(0, len(snaps) - 1, min(4, len(snaps))).round().astype(int))
    lat = result.lattice
    n = len(pick)
    aspect = (lat.H + 1.0) / (lat.ny + 0.5)
    fig = Figure(figsize=(3.2 * n + 1.0, 3.2 * aspect + 0.8), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    for k, (ax, i) in enumerate(zip(axes, pick, strict=True)):
        s = snaps[i]
        plot.plot_snapshot(
            lat,
            s.u,
            s.phi,
            s.p,
            result.params,
            ax=ax,
            colorbar=k == n - 1,
            label=f"{(s.p - 1) / float(result.params.dgamma):.2f}",
        )
        ax.set_title(f"after event {s.event}", fontsize=9)
        if k:
            ax.set_ylabel("")
    return plot.save_figure(fig, base)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        print("demo: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # report any failure as one clear line and a non-zero status
        print(f"demo: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
