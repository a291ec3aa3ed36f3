#!/usr/bin/env python
"""Fig. 7: the alpha' of Fig. 6 replotted against Gamma of eq. (Gamma).

Reads ``fig6_alpha_vs_invG.json`` from ``--out`` when it was written at the same scale;
otherwise runs the Fig. 6 sweep (its runs come from the shared cache when present). The paper:
the points collapse onto one curve for large K and the transition from alpha' ~ 1 (cracklike)
to ~ 0.5 (IP-like) lies near Gamma ~ 10. The JSON gives where each (K, dgamma) series crosses
alpha' = 0.75 and one pooled threshold Gamma*.

Usage::

    python scripts/reproduce/fig7_alpha_vs_Gamma.py --scale small
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import fig6_alpha_vs_invG as fig6  # noqa: E402

NAME = "fig7_alpha_vs_Gamma"


def load_rows(args):
    path = args.out / f"{fig6.NAME}.json"
    if path.exists() and not args.no_cache:
        d = json.loads(path.read_text())
        if d.get("scale") == args.scale:
            return d["lattice"][0], d["seeds"], d["points"], "read from " + path.name
    cfg, rows, _, _ = fig6.sweep(args)
    return cfg["n"], cfg["seeds"], common._jsonable(rows), "recomputed (fig6 sweep)"


def main(argv=None):
    args = common.parse(__doc__.split("\n\n")[0], argv)
    t0 = common.Timer()
    n, seeds, rows, source = load_rows(args)
    fig6.plot_alpha(
        args,
        NAME,
        rows,
        "Gamma",
        r"$\Gamma$ (eq. Gamma, onset pressure with $1-\Delta\gamma$)",
        rf"Fig. 7: {n}x{n}, {seeds} seeds per point",
        vline=10.0,
    )
    tr = fig6.transition(rows)
    data = {
        "lattice": [n, n],
        "seeds": seeds,
        "source": source,
        "points": rows,
        "transition": tr,
        "transition_unweighted_moments": fig6.transition(
            rows, key="alpha_prime_unweighted_moments"
        ),
        "transition_midlevel": fig6.transition(rows, level=fig6.midlevel(rows)),
    }
    common.write_json(args, NAME, data, t0.t0)
    print(f"{NAME}: pooled transition {tr['pooled']} ({t0():.1f} s)")
    return data


if __name__ == "__main__":
    common.script_main(main)
