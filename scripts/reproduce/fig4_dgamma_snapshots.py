#!/usr/bin/env python
"""Fig. 4: snapshots for (K, G) = (1e4, 1e3) and dgamma = 0.001, 0.01, 0.1.

Same run settings and panel statistics as Fig. 3 (``fig3_KG_snapshots``); the dgamma = 0.001
run is the (1e4, G/K = 0.1) panel of Fig. 3 and comes from the shared run cache when Fig. 3 ran
first. The paper: the invasion turns from cracklike to IP-like as dgamma grows.

Usage::

    python scripts/reproduce/fig4_dgamma_snapshots.py --scale small   # 32x32 (paper: 80x80)
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import fig3_KG_snapshots as fig3  # noqa: E402

NAME = "fig4_dgamma_snapshots"
K, G = 1e4, 1e3
DGAMMAS = (1e-3, 1e-2, 1e-1)


def main(argv=None):
    args = common.parse(__doc__.split("\n\n")[0], argv)
    t0 = common.Timer()
    cfg = fig3.CONFIG[args.scale]
    n = cfg["n"]
    runs, labels, panels = [], [], []
    for dg in common.bar(DGAMMAS, args, desc=NAME):
        res = common.run(
            args, n=n, K=K, G=G, dgamma=dg, seed=0, stop_depth=0.5, max_events=cfg["max_events"]
        )
        st = fig3.panel_stats(res, K, G, dg)
        st["event_cap"] = cfg["max_events"]
        panels.append(st)
        runs.append(res)
        kind = "crack" if st["cracklike"] else "IP"
        labels.append(rf"$\Delta\gamma$={dg:g}: {(res.p - 1) / dg:.2f}" + f"\n[{kind}]")
    fig3.snapshot_grid(
        args,
        NAME,
        runs,
        labels,
        rf"Fig. 4 ({n}x{n}, $\tilde K$=1e4, $\tilde G$=1e3); number = $(\tilde p-1)/\Delta\gamma$",
    )
    data = {
        "lattice": [n, n],
        "K": K,
        "G": G,
        "crack_fill_threshold": fig3.CRACK_FILL,
        "panels": panels,
    }
    common.write_json(args, NAME, data, t0.t0)
    print(
        f"{NAME}: "
        + ", ".join(f"{p['dgamma']:g}:{'C' if p['cracklike'] else 'IP'}" for p in panels)
        + f" ({t0():.1f} s)"
    )
    return data


if __name__ == "__main__":
    common.script_main(main)
