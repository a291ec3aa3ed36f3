#!/usr/bin/env python
"""Fig. 8: L/c(L) of the directed crack paths, c(L) averaged over random gamma sets.

``c(L) dgamma = min_D (gamma_D(L) - 1 + dgamma)`` over directed paths of ``L`` cells from the top
surface (:func:`jaxcrack.c_of_L`, a dynamic programme). For ``gamma`` uniform on
``[1 - dgamma, 1 + dgamma]``, ``c(L)`` does not depend on ``dgamma``. The paper averages ``c(L)``
over 100 seeds on a 40x40 lattice and finds ``min_L L/c(L) ~ 10``, the same value as the
transition ``Gamma ~ 10`` of Fig. 7. The inset shows one optimal path with ``L = 11``.

Usage::

    python scripts/reproduce/fig8_L_over_c.py --scale small   # 40x40, 100 seeds (cheap)
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402

NAME = "fig8_L_over_c"
CONFIG = {
    "smoke": dict(n=6, seeds=3, L_inset=5),
    "small": dict(n=40, seeds=100, L_inset=11),
    "paper": dict(n=40, seeds=100, L_inset=11),
}
DGAMMA = 1e-3


def compute(n, seeds, L_inset):
    lat = jc.TriangularLattice(n, n)
    gammas = jnp.stack([jc.random_gamma(s, lat, DGAMMA) for s in range(seeds)])
    c = np.asarray(jax.vmap(lambda g: jc.c_of_L(lat, g, DGAMMA))(gammas))  # (seeds, Lmax)
    L = np.arange(1, c.shape[1] + 1)
    c_mean = c.mean(axis=0)
    ratio = L / c_mean
    k = int(np.argmin(ratio))
    path = jc.observables.min_path(lat, np.asarray(gammas[0]), min(L_inset, L[-1]))
    return lat, gammas, L, c, c_mean, ratio, k, path


def main(argv=None):
    args = common.parse(__doc__.split("\n\n")[0], argv)
    t0 = common.Timer()
    cfg = CONFIG[args.scale]
    lat, gammas, L, c, c_mean, ratio, k, path = compute(**cfg)

    fig = common.figure((5.6, 4.2))
    ax = fig.add_subplot()
    ax.plot(L, ratio, "o-", ms=3, color="k", label=rf"$L/c(L)$, mean $c$ over {cfg['seeds']} seeds")
    ax.axhline(10.0, color="tab:blue", ls="--", lw=1, label=r"paper: $\Gamma \simeq 10$")
    ax.plot(L[k], ratio[k], "s", color="tab:red", ms=7, label=rf"min {ratio[k]:.2f} at $L={L[k]}$")
    ax.set_xlabel(r"$L$ (cells)")
    ax.set_ylabel(r"$L / c(L)$")
    ax.set_ylim(0, min(60.0, float(np.nanmax(ratio[1:])) * 1.1) if L.size > 1 else None)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(
        rf"$N_x=N_y={cfg['n']}$, $\gamma$ uniform in $[1-\Delta\gamma, 1+\Delta\gamma]$", fontsize=9
    )

    # Inset: the optimal path of L_inset cells for seed 0 over the gamma field (top rows only).
    from matplotlib.collections import PolyCollection

    from jaxcrack.plot import cell_polygons

    ins = ax.inset_axes([0.42, 0.1, 0.55, 0.45])
    polys = cell_polygons(lat)
    depth = max(int(np.ceil(len(path) / 2)) + 2, 3)
    yc = polys[path, :, 0].mean(axis=1)
    y0, y1 = float(yc.min()) - 6.0, float(yc.max()) + 6.0
    cy = polys[:, :, 0].mean(axis=1)
    keep = (lat.centroids[:, 0] < depth * np.sqrt(3) / 2) & (cy > y0 - 1) & (cy < y1 + 1)
    g0 = np.asarray(gammas[0])
    ins.add_collection(
        PolyCollection(
            polys[keep], array=g0[keep], cmap="viridis", edgecolors="0.6", linewidths=0.1
        )
    )
    ins.add_collection(
        PolyCollection(polys[path], facecolors="none", edgecolors="tab:red", linewidths=1.5)
    )
    ins.set_xlim(y0, y1)
    ins.set_ylim(depth * np.sqrt(3) / 2, 0)
    ins.set_aspect("equal")
    ins.set_xticks([])
    ins.set_yticks([])
    ins.set_title(f"optimal path, L = {len(path)} (seed 0)", fontsize=7)
    common.write_png(args, NAME, fig)

    data = {
        "lattice": [cfg["n"], cfg["n"]],
        "seeds": cfg["seeds"],
        "dgamma": DGAMMA,
        "L": L,
        "c_mean": c_mean,
        "c_std": c.std(axis=0),
        "L_over_c": ratio,
        "min_L_over_c": float(ratio[k]),
        "argmin_L": int(L[k]),
        "c_at_1": float(c_mean[0]),
        "inset_path": path,
        "paper": {"min_L_over_c": "about 10"},
    }
    common.write_json(args, NAME, data, t0.t0)
    print(f"{NAME}: min L/c(L) = {ratio[k]:.3f} at L = {L[k]} ({t0():.1f} s)")
    return data


if __name__ == "__main__":
    common.script_main(main)
