#!/usr/bin/env python
"""Print the measured numbers of the reproduction JSON files as Markdown tables.

Reads ``<out>/fig*.json`` (written by the figure scripts) and prints the tables used in
``docs/reproduction.md``: the per-panel statistics of Figs. 3 and 4, the alpha' sweep of Figs.
5-7, the onset check, the G = 0 check, Fig. 8 and the wall times.

Usage::

    python scripts/reproduce/summarize.py --out docs/reproduction
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import common


def _load(out, name):
    p = Path(out) / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def f(x, fmt=".3g"):
    return "n/a" if x is None else format(x, fmt)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=common.DEFAULT_OUT)
    args = ap.parse_args(argv)
    out = args.out

    d2 = _load(out, "fig2_drying")
    if d2:
        on, pc, run = d2["onset"], d2["percolation"], d2["run"]
        print("### Fig. 2\n")
        print(f"- events {run['n_events']}, stop {run['stop_reason']}, wall {run['wall_s']:.0f} s")
        print(
            f"- first flip (p-1)/dg = {on['reduced_first_flip']:.3f}; analytic (lattice gmin) "
            f"{(on['p_analytic_lattice_gamma_min'] - 1) / d2['dgamma']:.3f}; analytic (1-dg) "
            f"{(on['p_analytic_1_minus_dgamma'] - 1) / d2['dgamma']:.3f}; "
            f"diff {on['diff_in_dp']:.3f} dp"
        )
        print(
            f"- bottom strip reached: event {pc['elastic_event']}, dry fraction "
            f"{f(pc['elastic_dry_fraction'])}, (p-1)/dg {f(pc['elastic_reduced_p'])}; "
            f"plain IP dry fraction {f(pc['ip_dry_fraction'])}"
        )
        print(f"- snapshots: {d2['snapshots']}\n")

    for name in ("fig3_KG_snapshots", "fig4_dgamma_snapshots"):
        d = _load(out, name)
        if not d:
            continue
        print(f"### {name} ({d['lattice'][0]}x{d['lattice'][1]})\n")
        print(
            "| K | G/K | dgamma | Gamma | events | stop | (p-1)/dg | X_max | dry frac | fill | "
            "type | alpha' (1 seed) | shear-band cells | non-conv. | wall s |"
        )
        print("|" + "---|" * 15)
        for p in d["panels"]:
            print(
                f"| {p['K']:.0e} | {p['G_over_K']:g} | {p['dgamma']:g} | {p['Gamma']:.3g} | "
                f"{p['n_events']} | {p['stop_reason']} | {p['reduced_p_final']:.2f} | "
                f"{p['X_max']:.2f} | {p['dry_fraction']:.3f} | {p['fill_ratio']:.3f} | "
                f"{'crack' if p['cracklike'] else 'IP'} | "
                f"{f(p['alpha_prime_single_seed'], '.2f')} | "
                f"{p['shear_band_cells']['count']} | {100 * p['nonconverged_fraction']:.0f}% | "
                f"{p['wall_s']:.0f} |"
            )
        if "g0_check" in d:
            print()
            for r in d["g0_check"]:
                print(
                    f"- G = 0, K = {r['K']:.0e}, {r['lattice'][0]}x{r['lattice'][1]}: "
                    f"{r['identical_prefix']}/{r['events']} flips identical to plain IP, "
                    + (
                        f"dry set equal to IP's at the end of {r['avalanche_sets_equal']}/"
                        f"{r['avalanches']} avalanches, "
                        if "avalanches" in r
                        else ""
                    )
                    + f"all drying: {r['all_drying']}"
                )
        print()

    d6 = _load(out, "fig6_alpha_vs_invG")
    if d6:
        print(f"### Figs. 5-7 sweep ({d6['lattice'][0]}x{d6['lattice'][1]}, {d6['seeds']} seeds)\n")
        print(
            "| dgamma | K | G | G/K | Gamma | alpha' | seed std | alpha' (as printed) | events "
            "| stops | non-conv. |"
        )
        print("|" + "---|" * 11)
        for p in d6["points"]:
            print(
                f"| {p['dgamma']:g} | {p['K']:.0e} | {p['G']:g} | {p['G_over_K']:g} | "
                f"{p['Gamma']:.3g} | {f(p['alpha_prime'], '.2f')} | "
                f"{f(p['alpha_seed_std'], '.2f')} | "
                f"{f(p.get('alpha_prime_unweighted_moments'), '.2f')} | "
                f"{p['events_mean']:.0f} | {','.join(p['stop_reasons'])} | "
                f"{100 * p['nonconverged_fraction']:.0f}% |"
            )
        print()
        for key in ("transition", "transition_midlevel", "transition_unweighted_moments"):
            tr = d6.get(key)
            if not tr:
                continue
            pooled = tr["pooled"] or {}
            print(
                f"- {key} (alpha' = {tr['level']:.3f}): pooled Gamma* = "
                f"{f(pooled.get('Gamma_star'))} ({pooled.get('misclassified')} of "
                f"{pooled.get('points')} points on the wrong side); per (K, dgamma): "
                + ", ".join(
                    f"{s['K']:.0e}/{s['dgamma']:g}: {f(s['Gamma_cross'])}" for s in tr["per_series"]
                )
            )
        oc = d6["onset_check"]
        print(
            f"- onset: {oc['runs']} runs, max |p_first - p_analytic| = "
            f"{oc['max_abs_diff_in_dp']:.3f} dp, first cell = min-gamma top cell in all: "
            f"{oc['first_cell_is_min_gamma_top_all']}\n"
        )

    d8 = _load(out, "fig8_L_over_c")
    if d8:
        print(
            f"### Fig. 8: min L/c(L) = {d8['min_L_over_c']:.3f} at L = {d8['argmin_L']} "
            f"({d8['seeds']} seeds, {d8['lattice'][0]}x{d8['lattice'][1]}), "
            f"c(1) = {d8['c_at_1']:.4f}\n"
        )

    print("### Wall times\n")
    for name in (
        "fig2_drying",
        "fig3_KG_snapshots",
        "fig4_dgamma_snapshots",
        "fig5_delta_x",
        "fig6_alpha_vs_invG",
        "fig7_alpha_vs_Gamma",
        "fig8_L_over_c",
    ):
        d = _load(out, name)
        if d:
            print(f"| {name} | {d['wall_s']:.0f} s |")


if __name__ == "__main__":
    main()
