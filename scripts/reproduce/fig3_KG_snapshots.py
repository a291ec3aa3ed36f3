#!/usr/bin/env python
"""Fig. 3: snapshots for dgamma = 1e-3, K = 1e3, 1e4, 1e5 and G/K = 0.02, 0.1, 0.5.

Each run goes until the deepest dry cell passes half the thickness (``stop_depth = 0.5``) or an
event cap. Per panel the JSON records the number of events, the pressure, the fill ratio (dry
fraction over ``X_max``: ~``1/Ny`` for a one-cell-wide crack, ~0.3-0.5 for an IP cluster), a
single-seed ``alpha'``, ``Gamma`` of eq. (Gamma), the count of expanded wet bulk cells (shear
bands, Sec. III B) and the fraction of events whose relaxation did not converge.

It also checks the G = 0 equivalence with conventional invasion percolation (Sec. IV): the flip
order of a G = 0 run against a plain NumPy IP on the same gamma, for two values of K.

Usage::

    python scripts/reproduce/fig3_KG_snapshots.py --scale small   # 32x32 (paper: 80x80)
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import numpy as np  # noqa: E402

from jaxcrack import analytic  # noqa: E402
from jaxcrack import plot as jplot  # noqa: E402

NAME = "fig3_KG_snapshots"
DGAMMA = 1e-3
KS = (1e3, 1e4, 1e5)
RATIOS = (0.02, 0.1, 0.5)
CRACK_FILL = 0.15  # fill ratio below which a run is called cracklike
CONFIG = {
    "smoke": dict(n=6, max_events=12, hard_max_events=6, g0_n=6, g0_events=20),
    "small": dict(n=32, max_events=900, hard_max_events=120, g0_n=24, g0_events=200),
    "paper": dict(n=80, max_events=6000, hard_max_events=400, g0_n=40, g0_events=600),
}
# The shear-band corner (small K, G/K = 0.5) does not converge (docs/benchmarks.md, S3): each
# event costs many seconds there, so it gets its own event cap.
HARD = {(1e3, 0.5)}


def panel_stats(res, K, G, dgamma):
    s = common.run_summary(res)
    s.update(K=K, G=G, dgamma=dgamma, G_over_K=G / K)
    s["fill_ratio"] = common.fill_ratio(res)
    s["cracklike"] = bool(np.isfinite(s["fill_ratio"]) and s["fill_ratio"] < CRACK_FILL)
    a, err, _ = common.alpha_of([res])
    s["alpha_prime_single_seed"] = a
    s["alpha_prime_stderr"] = err
    s["Gamma"] = float(analytic.gamma_parameter(K, G, dgamma))
    s["shear_band_cells"] = common.shear_band_cells(res)
    s["reached_half_depth"] = res.stop_reason == "stop_depth"
    return s


def snapshot_grid(args, name, runs, labels, title):
    """A figure of final snapshots, one panel per run, in a grid of ``len(runs)`` panels."""
    nrow = 3 if len(runs) == 9 else 1
    ncol = len(runs) // nrow
    fig = common.figure((3.3 * ncol + 0.6, 3.2 * nrow + 0.4))
    axes = fig.subplots(nrow, ncol, squeeze=False)
    for ax, res, lab in zip(axes.ravel(), runs, labels, strict=True):
        jplot.plot_snapshot(
            res.lattice, res.u, res.phi, res.p, res.params, ax=ax, colorbar=False, edges=False
        )
        ax.set_title(lab, fontsize=8)
        ax.set_xlabel("")
        ax.set_ylabel("")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=9)
    return common.write_png(args, name, fig)


def g0_check(args, n, n_events):
    """Flip order at G = 0 against plain IP on the same gamma (two K)."""
    out = []
    for K in (1e3, 1e5):
        res = common.run(args, n=n, K=K, G=0.0, dgamma=DGAMMA, seed=1, max_events=n_events)
        lat = res.lattice
        ip = common.plain_invasion_percolation(lat, res.gamma, res.n_events)
        cells = np.asarray(res.events.cell)
        same = cells == ip[: cells.size]
        prefix = int(np.argmin(same)) if not same.all() else int(cells.size)
        # The order within an avalanche can differ where the set it dries does not: compare the
        # dry sets where p steps on (the last, capped avalanche counts too).
        p_index = np.asarray(res.events.p_index)
        ends = np.append(np.flatnonzero(np.diff(p_index) != 0) + 1, cells.size)
        sets_equal = sum(set(cells[:e].tolist()) == set(ip[:e].tolist()) for e in ends)
        out.append(
            {
                "K": K,
                "lattice": [n, n],
                "events": int(cells.size),
                "identical_prefix": prefix,
                "identical": bool(same.all()),
                "avalanches": int(ends.size),
                "avalanche_sets_equal": int(sets_equal),
                "all_drying": bool(np.all(np.asarray(res.events.dry) == 1)),
                "nonconverged_fraction": common.nonconverged_fraction(res),
            }
        )
    return out


def main(argv=None):
    args = common.parse(__doc__.split("\n\n")[0], argv)
    t0 = common.Timer()
    cfg = CONFIG[args.scale]
    n = cfg["n"]
    runs, labels, panels = [], [], []
    grid = [(K, r) for K in KS for r in RATIOS]
    for K, r in common.bar(grid, args, desc=NAME):
        G = r * K
        cap = cfg["hard_max_events"] if (K, r) in HARD else cfg["max_events"]
        res = common.run(args, n=n, K=K, G=G, dgamma=DGAMMA, seed=0, stop_depth=0.5, max_events=cap)
        st = panel_stats(res, K, G, DGAMMA)
        st["event_cap"] = cap
        panels.append(st)
        runs.append(res)
        kind = "crack" if st["cracklike"] else "IP"
        nc = (
            f", {100 * st['nonconverged_fraction']:.0f}% nonconv"
            if st["nonconverged_fraction"]
            else ""
        )
        labels.append(
            rf"$\tilde K$={K:.0e}, G/K={r:g}: {(res.p - 1) / DGAMMA:.2f}" + f"\n[{kind}{nc}]"
        )
    snapshot_grid(
        args,
        NAME,
        runs,
        labels,
        rf"Fig. 3 ({n}x{n}, $\Delta\gamma$=1e-3): rows $\tilde K$ = 1e3, 1e4, 1e5; "
        r"columns $\tilde G/\tilde K$ = 0.02, 0.1, 0.5; number = $(\tilde p-1)/\Delta\gamma$",
    )
    g0 = g0_check(args, cfg["g0_n"], cfg["g0_events"])
    data = {
        "lattice": [n, n],
        "dgamma": DGAMMA,
        "crack_fill_threshold": CRACK_FILL,
        "panels": panels,
        "g0_check": g0,
    }
    common.write_json(args, NAME, data, t0.t0)
    print(
        f"{NAME}: "
        + ", ".join(
            f"{p['K']:.0e}/{p['G_over_K']:g}:{'C' if p['cracklike'] else 'IP'}" for p in panels
        )
        + f" ({t0():.1f} s)"
    )
    return data


if __name__ == "__main__":
    common.script_main(main)
