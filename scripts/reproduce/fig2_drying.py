#!/usr/bin/env python
"""Fig. 2: the drying process after a cracklike invasion, (K, G) = (1e5, 2e4), dgamma = 1e-3.

Plots the dry fraction and ``X_max`` against ``(p-1)/dgamma`` with two snapshots at the paper's
``(p-1)/dgamma = 1.19`` and ``2.79``, and measures

- the first-flip pressure against eq. (air invasion condition) (``analytic.onset_pressure``
  with this lattice's smallest surface gamma, and with the long-surface form ``1 - dgamma``),
  and against the conventional IP onset ``p ~ 1 - dgamma``;
- the dry fraction when the dry region first reaches the bottom strip ("percolation"), against
  that of conventional invasion percolation (NumPy, no elasticity) on the same gamma.

Usage::

    python scripts/reproduce/fig2_drying.py --scale small    # 32x32 (paper: 80x80)
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import numpy as np  # noqa: E402

from jaxcrack import analytic  # noqa: E402
from jaxcrack import plot as jplot  # noqa: E402

NAME = "fig2_drying"
K, G, DGAMMA = 1e5, 2e4, 1e-3
SNAP_AT = (1.19, 2.79)  # (p-1)/dgamma of the paper's snapshots
P_END = 3.2  # run until (p-1)/dgamma exceeds this
CONFIG = {
    "smoke": dict(n=6, max_events=20, snapshot_every=1),
    # 40x40 (1500 events) did not finish in 67 min on the shared 2-core CPU, see the docs
    "small": dict(n=32, max_events=400, snapshot_every=2),
    # 80x80: the crack reaches the bottom by event 500 ((p-1)/dgamma = 2.35) and the layer then
    # dries in long avalanches at (p-1)/dgamma = 2.71-2.72 (a run of 2530 events reached 2.718
    # at dry fraction 0.20 in 68 min): the cap stops it at dry fraction 0.47.
    "paper": dict(n=80, max_events=6000, snapshot_every=5),
}


def pick_snapshots(snaps):
    """Per target of ``SNAP_AT``, the last snapshot at or below it (the first one when none is):
    ``snaps`` is ``[(event, p), ...]`` in event order; returns their events."""
    red = np.array([(p - 1) / DGAMMA for _, p in snaps])
    out = []
    for target in SNAP_AT:
        ok = np.flatnonzero(red <= target + 1e-9)
        out.append(snaps[int(ok[-1]) if ok.size else 0][0])
    return out


def reach_bottom(lat, order):
    """Index (0-based) of the first event in ``order`` that dries a cell of the bottom strip."""
    bottom = np.flatnonzero(np.asarray(lat.strip) == lat.nx - 2)
    hit = np.flatnonzero(np.isin(order, bottom))
    return int(hit[0]) if hit.size else None


def main(argv=None):
    args = common.parse(__doc__.split("\n\n")[0], argv)
    t0 = common.Timer()
    cfg = CONFIG[args.scale]
    n = cfg["n"]
    res = common.run(
        args,
        n=n,
        K=K,
        G=G,
        dgamma=DGAMMA,
        seed=0,
        snapshot_every=cfg["snapshot_every"],
        keep_snapshots=pick_snapshots,
        max_events=cfg["max_events"],
        p_max=1.0 + P_END * DGAMMA,
    )
    lat = res.lattice
    gamma = np.asarray(res.gamma)
    p_onset_lattice = analytic.surface_onset_pressure(lat, gamma, K, G)
    p_onset_long = float(analytic.onset_pressure(K, G, DGAMMA))
    dp = float(res.params.dp)

    # Percolation (first dry cell in the bottom strip): elastic run vs plain IP.
    order = np.asarray(res.events.cell)[np.asarray(res.events.dry) == 1]
    k_el = reach_bottom(lat, np.asarray(res.events.cell))
    ip_order = common.plain_invasion_percolation(lat, gamma)
    k_ip = reach_bottom(lat, ip_order)
    M = lat.num_cells
    perc = {
        "elastic_event": k_el,
        "elastic_dry_fraction": float(res.observables.dry_fraction[k_el])
        if k_el is not None
        else None,
        "elastic_reduced_p": (float(res.events.p[k_el]) - 1) / DGAMMA if k_el is not None else None,
        "ip_dry_fraction": (k_ip + 1) / M if k_ip is not None else None,
    }

    # Figure: curves on top, the two snapshots below.
    fig = common.figure((9.0, 7.6))
    gs = fig.add_gridspec(2, 2, height_ratios=[1.0, 1.15])
    jplot.plot_drying_curves(res, ax=fig.add_subplot(gs[0, :]))
    snaps = res.snapshots
    by_event = {s.event: s for s in snaps}
    picked = []
    for j, (target, event) in enumerate(
        zip(SNAP_AT, pick_snapshots([(s.event, s.p) for s in snaps]), strict=True)
    ):
        s = by_event[event]
        picked.append({"target": target, "event": s.event, "reduced_p": (s.p - 1) / DGAMMA})
        ax = fig.add_subplot(gs[1, j])
        jplot.plot_snapshot(lat, s.u, s.phi, s.p, res.params, ax=ax, colorbar=j == 1, edges=False)
        ax.set_title(f"after event {s.event} (paper: {target})", fontsize=8)
    common.write_png(args, NAME, fig)

    first_p = float(res.events.p[0]) if res.n_events else float("nan")
    data = {
        "lattice": [n, n],
        "K": K,
        "G": G,
        "dgamma": DGAMMA,
        "dp": dp,
        "run": common.run_summary(res),
        "onset": {
            "p_first_flip": first_p,
            "p_analytic_lattice_gamma_min": p_onset_lattice,
            "p_analytic_1_minus_dgamma": p_onset_long,
            "diff_in_dp": (first_p - p_onset_lattice) / dp,
            "reduced_first_flip": (first_p - 1) / DGAMMA,
            "reduced_ip_onset": -1.0,
        },
        "percolation": perc,
        "snapshots": picked,
        "n_dry_events": int(order.size),
    }
    common.write_json(args, NAME, data, t0.t0)
    print(
        f"{NAME}: {res.n_events} events, first flip (p-1)/dg = {(first_p - 1) / DGAMMA:.3f} "
        f"(analytic {(p_onset_lattice - 1) / DGAMMA:.3f}), percolation dry fraction "
        f"{perc['elastic_dry_fraction']} vs IP {perc['ip_dry_fraction']} ({t0():.1f} s)"
    )
    return data


if __name__ == "__main__":
    common.script_main(main)
