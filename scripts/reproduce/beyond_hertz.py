#!/usr/bin/env python
"""Beyond the paper: third-order elasticity (nu = 2) against Hertzian contacts (nu = 3/2).

The paper runs every simulation at ``nu = 2``, but its cracking criterion is written for any
``nu``: ``Gamma = K^(1/nu) dgamma / (g_nu(G/K) p^(1+1/nu))`` (eq. Gamma), with the transition from
crack-like (``alpha' ~ 1``) to IP-like (``alpha' ~ 0.5``) invasion near ``Gamma ~ 10``. If the
criterion holds, the ``nu = 3/2`` points must fall on the same ``alpha'(Gamma)`` curve as the
``nu = 2`` points, even though the same (K, G) gives a different Gamma for each. The onset
pressure of eq. (air invasion condition) is checked for both as well.

The runs go through :mod:`jaxcrack.sweep` (the engine behind ``jaxcrack sweep``): one point per
(nu, K, G/K) with its seeds, hashed directories under ``<out>/.cache/sweep-hertz-<scale>``, so a
rerun skips finished points and resumes unfinished ones. ``--workers`` sets the LocalCluster
size (default 1: the reproduction set shares a 2-core machine); ``--workers 0`` runs serially in
this process.

Usage::

    python scripts/reproduce/beyond_hertz.py --scale small
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import numpy as np  # noqa: E402

from jaxcrack import sweep  # noqa: E402

NAME = "beyond_hertz"
DGAMMA = 1e-3
NUS = (2.0, 1.5)

SCALES = {
    "smoke": dict(size=6, seeds="0:1", K=(1e4,), GK=(0.05,), stop_dry_fraction=0.15),
    # X_0 = 1.5 (the alpha' window is X_0 < 1) is a dry fraction of 1.5 dV^-1 / (2 (nx-1)).
    "small": dict(
        size=24, seeds="0:4", K=(1e3, 1e4, 1e5), GK=(0.01, 0.05, 0.25), stop_dry_fraction=0.08
    ),
    "paper": dict(
        size=40, seeds="0:8", K=(1e3, 1e4, 1e5), GK=(0.005, 0.02, 0.1, 0.5), stop_dry_fraction=0.06
    ),
}


def build_spec(cfg) -> sweep.SweepSpec:
    points = [
        dict(nu=nu, K=K, G=round(K * gk, 12)) for nu in NUS for K in cfg["K"] for gk in cfg["GK"]
    ]
    raw = {
        "sweep": {"x0_max": 1.0},
        "base": dict(
            size=cfg["size"],
            dgamma=DGAMMA,
            seeds=cfg["seeds"],
            stop_dry_fraction=cfg["stop_dry_fraction"],
            stop_depth=0.9,
            checkpoint_seconds=120.0,
        ),
        "points": points,
    }
    return sweep.spec_from_dict(raw, source=NAME)


def plot(rows):
    fig = common.figure((8.6, 3.4))
    ax1, ax2 = fig.subplots(1, 2)
    for nu, mk in zip(NUS, "os", strict=True):
        r = [x for x in rows if x["nu"] == nu and math.isfinite(x["alpha_prime"])]
        ax1.errorbar(
            [x["Gamma"] for x in r],
            [x["alpha_prime"] for x in r],
            yerr=[x["alpha_prime_err"] if math.isfinite(x["alpha_prime_err"]) else 0 for x in r],
            fmt=mk,
            capsize=2,
            label=rf"$\nu={nu:g}$",
        )
        rr = [x for x in rows if x["nu"] == nu]
        ax2.plot(
            [(x["p_onset"] - 1) / x["dgamma"] for x in rr],
            [(x["p_first_flip"] - 1) / x["dgamma"] for x in rr],
            mk,
            label=rf"$\nu={nu:g}$",
        )
    ax1.set_xscale("log")
    ax1.axvline(10, color="0.6", lw=0.8, ls=":")
    ax1.axhline(1.0, color="0.8", lw=0.6)
    ax1.axhline(0.5, color="0.8", lw=0.6)
    ax1.set_xlabel(r"$\Gamma$ (eq. Gamma)")
    ax1.set_ylabel(r"$\alpha'$")
    ax1.legend(fontsize=8)
    lim = [min(ax2.get_xlim()[0], ax2.get_ylim()[0]), max(ax2.get_xlim()[1], ax2.get_ylim()[1])]
    ax2.plot(lim, lim, color="0.6", lw=0.8)
    ax2.set_xlabel(r"analytic onset $(\tilde p_c-1)/\Delta\gamma$, $\gamma_{min}=1-\Delta\gamma$")
    ax2.set_ylabel(r"first flip $(\tilde p-1)/\Delta\gamma$ (seed mean)")
    ax2.legend(fontsize=8)
    return fig


def main(argv=None):
    ap = common.parser(__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=1, help="LocalCluster workers; 0 = serial")
    args = ap.parse_args(argv)
    if args.workers < 0:
        ap.error(f"--workers must be >= 0, got {args.workers}")
    args.progress = sys.stderr.isatty() if args.progress is None else args.progress
    args.out = Path(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    cfg = SCALES[args.scale]
    spec = build_spec(cfg)
    sdir = args.out / ".cache" / f"sweep-hertz-{args.scale}"
    if args.no_cache and sdir.exists():
        import shutil

        shutil.rmtree(sdir)
    if args.workers == 0:
        sweep.write_listing(sdir, spec)
        status = [sweep.run_point(sdir, spec, i) for i in range(len(spec.points))]
        if any(s not in ("complete", "skipped") for s in status):
            raise SystemExit(f"sweep points did not complete: {status}; rerun to retry them")
    else:
        rep = sweep.run_sweep(sdir, spec, workers=args.workers, progress=args.progress)
        if rep.failed:
            raise SystemExit(f"{rep.failed} sweep points failed; rerun to retry them")
    _, _, rows = sweep.summarize(sdir, formats=("png",))
    fig = plot(rows)
    common.write_png(args, NAME, fig)
    keep = ("nu", "K", "G", "Gamma", "alpha_prime", "alpha_prime_err", "alpha_prime_points")
    keep += ("p_onset", "p_first_flip", "events_per_seed", "n_finished", "stop_reasons")
    table = [{k: r[k] for k in keep} for r in rows]
    for r in table:
        r["onset_gap_dgamma"] = (r["p_first_flip"] - r["p_onset"]) / DGAMMA
    by_nu = {}
    for nu in NUS:
        r = [x for x in table if x["nu"] == nu and math.isfinite(x["alpha_prime"])]
        crack = [x["alpha_prime"] for x in r if x["Gamma"] < 10]
        ip = [x["alpha_prime"] for x in r if x["Gamma"] >= 10]
        by_nu[str(nu)] = dict(
            alpha_mean_Gamma_below_10=float(np.mean(crack)) if crack else None,
            alpha_mean_Gamma_above_10=float(np.mean(ip)) if ip else None,
            n_below=len(crack),
            n_above=len(ip),
        )
    data = dict(dgamma=DGAMMA, size=cfg["size"], seeds=cfg["seeds"], rows=table, by_nu=by_nu)
    common.write_json(args, NAME, data, t0)
    for r in table:
        print(
            f"nu={r['nu']:g} K={r['K']:g} G={r['G']:g}: Gamma={r['Gamma']:.3g} "
            f"alpha'={r['alpha_prime']:.3f}+-{r['alpha_prime_err']:.3f} "
            f"onset gap {r['onset_gap_dgamma']:+.3f} dgamma"
        )
    print(by_nu)
    return data


if __name__ == "__main__":
    common.script_main(main)
