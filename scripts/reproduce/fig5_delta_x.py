#!/usr/bin/env python
"""Fig. 5: Delta X against X_0 for K = 1000, dgamma = 0.001 and several G.

``Delta X = sqrt(2 X_1 - X_0^2)`` with ``X_1`` averaged over the seeds at equal ``X_0`` (paper:
8 seeds on 40x40). The runs are the ``K = 1e3``, ``dgamma = 1e-3`` slice of the Fig. 6 sweep
(``fig6_alpha_vs_invG``), from the shared cache when Fig. 6 ran first. The paper: the invasion
changes from IP-like (``alpha' ~ 0.5``) to cracklike (``alpha' ~ 1``) as G grows.

Usage::

    python scripts/reproduce/fig5_delta_x.py --scale small   # 24x24, 4 seeds
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import fig6_alpha_vs_invG as fig6  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402

NAME = "fig5_delta_x"
K, DGAMMA = 1e3, 1e-3


def main(argv=None):
    args = common.parse(__doc__.split("\n\n")[0], argv)
    t0 = common.Timer()
    cfg = fig6.CONFIG[args.scale]
    K_, dg_ = (K, DGAMMA) if args.scale != "smoke" else (cfg["Ks"][0], cfg["dgammas"][0])
    fig = common.figure((5.8, 4.6))
    ax = fig.add_subplot()
    curves = []
    cmap = __import__("matplotlib").colormaps["viridis"]
    ratios = cfg["ratios"]
    for i, r in enumerate(common.bar(ratios, args, desc=NAME)):
        G = r * K_
        runs = fig6.runs_at(args, cfg, K_, G, dg_)
        X0, X1 = common.first_per_x0_mean(runs)
        DX = np.asarray(jc.delta_x(X0, X1))
        a, err, per = common.alpha_of(runs)
        ok = (X0 > 0) & (DX > 0)
        c = cmap(i / max(len(ratios) - 1, 1))
        ax.plot(
            X0[ok],
            DX[ok],
            "o-",
            ms=2.5,
            lw=0.8,
            color=c,
            label=rf"$\tilde G$={G:g}: $\alpha'$={a:.2f}",
        )
        curves.append(
            {
                "G": G,
                "alpha_prime": a,
                "alpha_fit_stderr": err,
                "alpha_per_seed": per,
                "X0": X0[ok],
                "DeltaX": DX[ok],
                "nonconverged_fraction": float(
                    np.mean([common.nonconverged_fraction(x) for x in runs])
                ),
            }
        )
    xs = np.array([0.05, 1.0])
    for slope, ls in ((0.5, "--"), (1.0, ":")):
        ax.plot(xs, 0.5 * xs**slope, ls, color="0.4", lw=1, label=rf"slope {slope:g}")
    ax.axvline(1.0, color="0.6", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(r"$X_0$ (mean dry depth, cell edges; area-weighted)")
    ax.set_ylabel(r"$\Delta X$")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left")
    n = cfg["n"]
    ax.set_title(
        rf"Fig. 5: $\tilde K$={K_:g}, $\Delta\gamma$={dg_:g}, {n}x{n}, "
        rf"mean $X_1$ of {cfg['seeds']} seeds",
        fontsize=9,
    )
    common.write_png(args, NAME, fig)
    data = {"lattice": [n, n], "K": K_, "dgamma": dg_, "seeds": cfg["seeds"], "curves": curves}
    common.write_json(args, NAME, data, t0.t0)
    print(
        f"{NAME}: "
        + ", ".join(f"G={c['G']:g}: {c['alpha_prime']:.2f}" for c in curves)
        + f" ({t0():.1f} s)"
    )
    return data


if __name__ == "__main__":
    common.script_main(main)
