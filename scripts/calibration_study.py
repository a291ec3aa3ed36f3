"""Recovery of K and G by jaxcrack.calibrate against the number of events (docs/calibration.md).

For an IP-like and a crack-like case at 24 x 24, each at the default dp and at a dp 100 times
finer, one run is simulated with known (K, G); then the fit is started a factor 3 off in both
(3 K, G / 3) and given the first n flips, for several n. Written: docs/calibration/study.json
(one record per case and n: estimate, standard errors, error in standard errors, chi2,
identifiability, cost) and docs/calibration/study.png/.pdf. Resumable: finished records are
kept in the JSON and not recomputed (--fresh recomputes everything).

    python scripts/calibration_study.py [--nx 24] [--events 10,20,40,80] [--out docs/calibration]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import calibrate, observation  # noqa: E402
from jaxcrack.plot import save_figure  # noqa: E402

CASES = {
    "ip": {"K": 1e4, "G": 1e3, "dgamma": 1e-2, "label": "IP-like"},
    "crack": {"K": 1e5, "G": 2e4, "dgamma": 1e-3, "label": "crack-like"},
}
FINE = {"default": 1.0, "fine": 100.0}


def _run(case, fine, nx, n_max, seed):
    c = CASES[case]
    prm = jc.Params(c["K"], c["G"], c["dgamma"], dp=c["dgamma"] / 500 / FINE[fine])
    lat = jc.TriangularLattice(nx, nx)
    t = time.perf_counter()
    r = jc.simulate(lat, jc.random_gamma(seed, lat, c["dgamma"]), prm, max_events=n_max)
    return r, time.perf_counter() - t


def _record(case, fine, n, cal, truth, sim_s):
    z = (cal.theta - truth) / cal.stderr
    d = cal.to_dict()
    return {
        "case": case,
        "dp": fine,
        "n_events": n,
        "n_leading": int(len(cal.events)),
        "kinds": d["kinds"],
        "converged": cal.converged,
        "message": cal.message,
        "K": cal.K,
        "G": cal.G,
        "stderr_logK": float(cal.stderr[0]),
        "stderr_logG": float(cal.stderr[1]),
        "error_logK": float(cal.theta[0] - truth[0]),
        "error_logG": float(cal.theta[1] - truth[1]),
        "error_in_se": [float(v) for v in z],
        "chi2": cal.chi2,
        "dof": cal.dof,
        "identifiability": cal.identifiability(),
        "checks": cal.checks,
        "evaluations": cal.evaluations,
        "fit_s": cal.wall_s,
        "simulate_s": sim_s,
    }


def _figure(records):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.0, 4.0), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, name in zip(axes, ("logK", "logG"), strict=True):
        for (case, fine), mk in zip(
            [(c, f) for c in CASES for f in FINE], ("o-", "s--", "^-", "v--"), strict=True
        ):
            rs = sorted(
                (r for r in records if r["case"] == case and r["dp"] == fine),
                key=lambda r: r["n_leading"],
            )
            if not rs:
                continue
            n = [r["n_leading"] for r in rs]
            lab = f"{CASES[case]['label']}, {fine} dp"
            (line,) = ax.plot(n, [r[f"stderr_{name}"] for r in rs], mk, label=f"{lab}: std. error")
            ax.plot(
                n,
                [abs(r[f"error_{name}"]) for r in rs],
                mk[0],
                color=line.get_color(),
                mfc="none",
                ms=9,
                ls="none",
                label=f"{lab}: |error|",
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("leading events used")
        ax.set_title(rf"$\log \tilde {name[-1]}$", fontsize=10)
    axes[0].set_ylabel("error and standard error (log units)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=7)
    return fig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nx", type=int, default=24)
    ap.add_argument("--events", default="10,20,40,80")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/calibration")
    ap.add_argument("--cases", default="ip,crack")
    ap.add_argument("--dps", default="default,fine")
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    ns = [int(v) for v in args.events.split(",")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    f = out / "study.json"
    data = {"records": []} if args.fresh or not f.is_file() else json.loads(f.read_text())
    data.update(nx=args.nx, seed=args.seed, start="(3 K, G / 3)", versions=jc.results.versions())
    done = {(r["case"], r["dp"], r["n_events"]) for r in data["records"]}
    for case in args.cases.split(","):
        for fine in args.dps.split(","):
            todo = [n for n in ns if (case, fine, n) not in done]
            if not todo:
                continue
            res, sim_s = _run(case, fine, args.nx, max(ns), args.seed)
            obs = observation.from_result(res)
            c = CASES[case]
            truth = np.log([c["K"], c["G"]])
            for n in todo:
                cal = calibrate.fit(obs, 3 * c["K"], c["G"] / 3, n_events=n, progress=True)
                rec = _record(case, fine, n, cal, truth, sim_s)
                print(
                    json.dumps({k: rec[k] for k in ("case", "dp", "n_events", "n_leading")})
                    + f" z={np.round(rec['error_in_se'], 2)} se=({rec['stderr_logK']:.2e},"
                    f" {rec['stderr_logG']:.2e}) fit {rec['fit_s']:.0f} s",
                    flush=True,
                )
                data["records"].append(rec)
                f.write_text(json.dumps(data, indent=1))
    save_figure(_figure(data["records"]), out / "study")
    print(f"wrote {f} and {out / 'study'}.png/.pdf")


if __name__ == "__main__":
    main()
