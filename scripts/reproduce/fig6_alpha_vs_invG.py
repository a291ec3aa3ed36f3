#!/usr/bin/env python
"""Fig. 6: alpha' against 1/G for several K and dgamma (and the sweep shared by Figs. 5 and 7).

For every ``(K, G, dgamma)`` of the grid, ``seeds`` runs go until ``X_0`` passes ``X0_STOP``
(via ``stop_dry_fraction``, since ``X_0 = 2 (nx-1) dV * dry_fraction``) or the deepest dry cell
reaches 95 % of the thickness (a crack through the layer). ``X_1`` is averaged over the seeds at
equal ``X_0`` (first event reaching each ``X_0``, as :func:`jaxcrack.plot.plot_delta_x`) and
``alpha'`` is the least-squares slope of ``log Delta X`` on ``log X_0`` for ``X_0 < 1``
(area-weighted moments: ``X_0`` is the mean dry depth in cell edges). Error bars are the
standard deviation of the single-seed slopes.

The JSON (``fig6_alpha_vs_invG.json``) holds every grid point (``alpha'``, ``Gamma`` of
eq. (Gamma), the non-converged fraction) and the onset check of every run (first-flip pressure
against ``analytic.onset_pressure`` with that run's smallest surface gamma); Fig. 7 reads it.

Usage::

    python scripts/reproduce/fig6_alpha_vs_invG.py --scale small   # 24x24, 4 seeds
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import numpy as np  # noqa: E402

from jaxcrack import analytic  # noqa: E402

NAME = "fig6_alpha_vs_invG"
X0_STOP = 1.5
CONFIG = {
    "smoke": dict(n=6, seeds=1, Ks=(1e4,), ratios=(0.01, 0.1), dgammas=(1e-2,), max_events=40),
    "small": dict(
        n=24,
        seeds=4,
        Ks=(1e3, 1e4, 1e5),
        ratios=(0.003, 0.01, 0.03, 0.1, 0.3),
        dgammas=(1e-3, 1e-2),
        max_events=400,
    ),
    "paper": dict(
        n=40,
        seeds=8,
        Ks=(1e3, 1e4, 1e5),
        ratios=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5),
        dgammas=(1e-3, 1e-2),
        max_events=1500,
    ),
}
MARKERS = {1e-3: "o", 1e-2: "s", 1e-1: "^"}
COLORS = {1e3: "tab:red", 1e4: "tab:green", 1e5: "tab:blue"}


def points(cfg):
    return [(K, r * K, dg) for dg in cfg["dgammas"] for K in cfg["Ks"] for r in cfg["ratios"]]


def stop_fraction(n):
    from jaxcrack.lattice import CELL_AREA

    return min(X0_STOP / (2 * (n - 1) * CELL_AREA), 1.0)


def run_kwargs(cfg, K, G, dg):
    """The :func:`common.run` keywords of the ``seeds`` runs of one grid point."""
    n = cfg["n"]
    return [
        dict(
            n=n,
            K=K,
            G=G,
            dgamma=dg,
            seed=s,
            stop_dry_fraction=stop_fraction(n),
            stop_depth=0.95,
            max_events=cfg["max_events"],
        )
        for s in range(cfg["seeds"])
    ]


def runs_at(args, cfg, K, G, dg):
    """The ``seeds`` runs of one grid point (from the cache when present)."""
    return [common.run(args, **kw) for kw in run_kwargs(cfg, K, G, dg)]


def onset_rows(runs, K, G, dg):
    rows = []
    for r in runs:
        if not r.n_events:
            continue
        lat = r.lattice
        pa = analytic.surface_onset_pressure(lat, r.gamma, K, G)
        dp = float(r.params.dp)
        rows.append(
            {
                "K": K,
                "G": G,
                "dgamma": dg,
                "p_first": float(r.events.p[0]),
                "p_analytic": pa,
                "diff_in_dp": (float(r.events.p[0]) - pa) / dp,
                "first_cell_is_min_gamma_top": int(r.events.cell[0])
                == int(
                    np.flatnonzero(lat.top_cells)[np.argmin(np.asarray(r.gamma)[lat.top_cells])]
                ),
            }
        )
    return rows


def sweep(args):
    """Run (or load) the whole grid; returns ``(cfg, rows, onset, runs_by_point)``."""
    cfg = CONFIG[args.scale]
    rows, onset, by_point = [], [], {}
    # With --workers > 1 every run of the grid is computed first, in parallel.
    common.prefetch(args, [kw for pt in points(cfg) for kw in run_kwargs(cfg, *pt)])
    for K, G, dg in common.bar(points(cfg), args, desc="sweep"):
        runs = runs_at(args, cfg, K, G, dg)
        by_point[(K, G, dg)] = runs
        a, err, per = common.alpha_of(runs)
        per = np.asarray(per, dtype=float)
        a_unw = common.alpha_of(runs, weighted=False)[0]
        rows.append(
            {
                "K": K,
                "G": G,
                "dgamma": dg,
                "G_over_K": G / K,
                "inv_G": 1.0 / G,
                "Gamma": float(analytic.gamma_parameter(K, G, dg)),
                "alpha_prime": a,
                "alpha_fit_stderr": err,
                "alpha_seed_std": float(np.nanstd(per)) if np.isfinite(per).any() else None,
                "alpha_per_seed": per,
                "alpha_prime_unweighted_moments": a_unw,
                "seeds": len(runs),
                "events_mean": float(np.mean([r.n_events for r in runs])),
                "stop_reasons": sorted({r.stop_reason for r in runs}),
                "nonconverged_fraction": float(
                    np.mean([common.nonconverged_fraction(r) for r in runs])
                ),
                # compute time of the point's runs, whichever process computed them (a run
                # directory sums its sessions; a pickled result keeps its own)
                "wall_s": float(sum(getattr(r, "wall_s", 0.0) for r in runs)),
                "events_total": int(sum(r.n_events for r in runs)),
            }
        )
        onset.extend(onset_rows(runs, K, G, dg))
    return cfg, rows, onset, by_point


def transition(rows, level=0.75, key="alpha_prime"):
    """Where alpha' crosses ``level``: per (K, dgamma) series (log-linear interpolation in
    Gamma), and one pooled threshold Gamma* that best separates alpha' > level (Gamma < Gamma*)
    from alpha' < level over all points."""
    series = {}
    for r in rows:
        a = r.get(key)
        if a is not None and np.isfinite(a):
            series.setdefault((r["K"], r["dgamma"]), []).append((r["Gamma"], a))
    per = []
    for (K, dg), pts in sorted(series.items()):
        pts.sort()
        cross = None
        for (g1, a1), (g2, a2) in zip(pts, pts[1:], strict=False):
            if (a1 - level) * (a2 - level) <= 0 and a1 != a2:
                t = (a1 - level) / (a1 - a2)
                cross = float(np.exp(np.log(g1) + t * (np.log(g2) - np.log(g1))))
                break
        per.append(
            {"K": K, "dgamma": dg, "Gamma_cross": cross, "Gamma_range": [pts[0][0], pts[-1][0]]}
        )
    allp = [p for pts in series.values() for p in pts]
    best = None
    if allp:
        gs = np.array(sorted({g for g, _ in allp}))
        cands = np.sqrt(gs[1:] * gs[:-1]) if gs.size > 1 else gs
        errs = [sum((a > level) != (g < c) for g, a in allp) for c in cands]
        k = int(np.argmin(errs))
        best = {"Gamma_star": float(cands[k]), "misclassified": int(errs[k]), "points": len(allp)}
    return {"level": level, "per_series": per, "pooled": best}


def _draw_alpha(ax, rows, xkey, key, err_key, vline):
    for dg in sorted({r["dgamma"] for r in rows}):
        for K in sorted({r["K"] for r in rows}):
            sel = sorted(
                (r for r in rows if r["K"] == K and r["dgamma"] == dg), key=lambda r: r[xkey]
            )
            x = np.array([r[xkey] for r in sel])
            y = np.array([np.nan if r.get(key) is None else r[key] for r in sel], float)
            e = np.array(
                [np.nan if err_key is None or r.get(err_key) is None else r[err_key] for r in sel],
                float,
            )
            filled = dg == min(r["dgamma"] for r in rows)
            c = COLORS.get(K, "k")
            ax.errorbar(
                x,
                y,
                yerr=np.nan_to_num(e) if err_key else None,
                fmt=MARKERS.get(dg, "d") + "-",
                color=c,
                mfc=c if filled else "white",
                ms=5,
                lw=0.8,
                capsize=2,
                label=rf"$\tilde K$={K:.0e}, $\Delta\gamma$={dg:g}",
            )
    ax.axhline(1.0, color="0.5", ls=":", lw=1)
    ax.axhline(0.5, color="0.5", ls=":", lw=1)
    if vline is not None:
        ax.axvline(
            vline, color="tab:blue", ls="--", lw=1, label=rf"paper: $\Gamma \simeq {vline:g}$"
        )
    ax.set_xscale("log")
    ax.set_ylim(0.2, 1.15)
    ax.grid(alpha=0.3, which="both")


def midlevel(rows, key="alpha_prime", gamma_min=100.0):
    """Half-way between the measured IP-like plateau (median alpha' of the points with
    Gamma > gamma_min) and 1 (cracklike): the transition level when the IP-like alpha' is not
    0.5."""
    low = [r[key] for r in rows if r["Gamma"] > gamma_min and r.get(key) is not None]
    return float(0.5 * (np.median(low) + 1.0)) if low else 0.75


def plot_alpha(args, name, rows, xkey, xlabel, title, vline=None):
    """Two panels: alpha' from the area-weighted moments (jaxcrack's convention, error bars =
    spread of single-seed fits) and from the moments as printed in the paper (no dV)."""
    fig = common.figure((10.5, 4.4))
    a1, a2 = fig.subplots(1, 2, sharey=True)
    _draw_alpha(a1, rows, xkey, "alpha_prime", "alpha_seed_std", vline)
    _draw_alpha(a2, rows, xkey, "alpha_prime_unweighted_moments", None, vline)
    a1.set_ylabel(r"$\alpha'$ (fit of $\Delta X \propto X_0^{\alpha'}$, $X_0<1$)")
    a1.set_title("area-weighted moments (jaxcrack convention)", fontsize=9)
    a2.set_title(r"moments as printed, $X_k=\sum x^k\phi/N_y$ (no $dV$)", fontsize=9)
    for ax in (a1, a2):
        ax.set_xlabel(xlabel)
    a2.legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=9)
    return common.write_png(args, name, fig)


def main(argv=None):
    args = common.parse(__doc__.split("\n\n")[0], argv)
    t0 = common.Timer()
    cfg, rows, onset, _ = sweep(args)
    n = cfg["n"]
    plot_alpha(
        args,
        NAME,
        rows,
        "inv_G",
        r"$1/\tilde G$",
        rf"Fig. 6: {n}x{n}, {cfg['seeds']} seeds per point (filled: smallest $\Delta\gamma$)",
    )
    diffs = np.array([o["diff_in_dp"] for o in onset])
    data = {
        "lattice": [n, n],
        "seeds": cfg["seeds"],
        "X0_stop": X0_STOP,
        "fit_window": "0 < X_0 < 1 (area-weighted moments)",
        "points": rows,
        "transition": transition(rows),
        "transition_unweighted_moments": transition(rows, key="alpha_prime_unweighted_moments"),
        "transition_midlevel": transition(rows, level=midlevel(rows)),
        "onset_check": {
            "runs": len(onset),
            "max_abs_diff_in_dp": float(np.max(np.abs(diffs))) if diffs.size else None,
            "first_cell_is_min_gamma_top_all": bool(
                all(o["first_cell_is_min_gamma_top"] for o in onset)
            ),
            "rows": onset,
        },
        "nonconverged_fraction_max": max(r["nonconverged_fraction"] for r in rows),
    }
    common.write_json(args, NAME, data, t0.t0)
    print(f"{NAME}: {len(rows)} points, transition {data['transition']['pooled']} ({t0():.1f} s)")
    return data


if __name__ == "__main__":
    common.script_main(main)
