"""Sweep summaries: one ``summary.csv`` row per point, and the alpha' figures (paper, Figs. 6
and 7), written by ``jaxcrack summarize`` (:func:`summarize`).
"""

from __future__ import annotations

import csv
import json
from io import StringIO
from pathlib import Path

from .files import atomic_write
from .sweep_dirs import (
    POINT_JSON,
    POINTS_DIR,
    SWEEP_JSON,
    listed_points,
    marker_state,
    seed_dir_name,
)
from .sweep_spec import Point, SpecError, seeds_text

__all__ = [
    "SUMMARY_COLUMNS",
    "seed_averaged_delta_x",
    "point_row",
    "summary_csv_text",
    "alpha_figure",
    "summarize",
]

SUMMARY_COLUMNS = (
    "index",
    "hash",
    "status",
    "nx",
    "ny",
    "K",
    "G",
    "dgamma",
    "nu",
    "b",
    "dp",
    "stop_depth",
    "stop_dry_fraction",
    "max_events",
    "p_max",
    "solver",
    "gtol",
    "seeds",
    "n_seeds",
    "n_finished",
    "Gamma",
    "p_onset",
    "p_first_flip",
    "alpha_prime",
    "alpha_prime_err",
    "alpha_prime_points",
    "dry_fraction",
    "dry_fraction_std",
    "events",
    "events_per_seed",
    "run_time_s",
    "stop_reasons",
)


def seed_averaged_delta_x(results) -> tuple:
    """``(X0, DX)`` with ``X_1`` averaged over the runs at equal ``X_0`` (the paper's average
    over eight simulations), each run contributing its first event at that ``X_0``; the same
    averaging as :func:`jaxcrack.plot.plot_delta_x`."""
    import numpy as np

    from .observables import delta_x
    from .plot import first_per_x0

    tables = [
        first_per_x0(np.asarray(r.observables.X_0), np.asarray(r.observables.X_1))
        for r in results
        if r.n_events
    ]
    if not tables:
        return np.zeros(0), np.zeros(0)
    keys = sorted(set().union(*tables))
    X0 = np.array(keys, dtype=np.float64)
    X1 = np.array([np.mean([t[k] for t in tables if k in t]) for k in keys], dtype=np.float64)
    return X0, np.asarray(delta_x(X0, X1), dtype=np.float64)


def point_row(pdir, point: Point | None = None, *, x0_max: float = 1.0) -> dict:
    """The summary row of one point directory (see :data:`SUMMARY_COLUMNS`).

    Gamma and p_onset are the closed forms (eq. Gamma, onset with gamma_min = 1 - dgamma);
    p_first_flip is the pressure of the first flip averaged over the seeds; alpha' is fitted on
    ``0 < X_0 < x0_max`` to the seed-averaged Delta X (err: standard error of the slope, nan
    with two points; both nan when fewer than two points fall in the window); dry_fraction is
    the mean (and std) of the final dry fraction; events the total number of flips of all seeds;
    run_time_s the summed compute time of the seeds (from their manifests).
    """
    import warnings

    import numpy as np

    from . import analytic, rundir
    from .observables import alpha_prime

    pdir = Path(pdir)
    info = json.loads((pdir / POINT_JSON).read_text())
    params = info["params"]
    if point is None:
        point = Point(-1, params, info["hash"])
    status, _ = marker_state(pdir, point)
    results, walls, reasons, statuses = [], [], [], []
    for s in params["seeds"]:
        rd = pdir / seed_dir_name(s)
        if not (rd / rundir.MANIFEST).is_file():
            continue
        try:
            m = rundir.read_manifest(rd)
            res = rundir.load_run(rd)
        except (rundir.RunDirError, OSError):
            continue
        results.append(res)
        walls.append(float(m.get("wall_time_s", 0.0)))
        reasons.append(str(m.get("stop_reason")))
        statuses.append(m.get("status"))
    K, G, dg, nu = params["K"], params["G"], params["dgamma"], params["nu"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p_on = float(analytic.onset_pressure(K, G, dg, nu))
        gam = float(analytic.gamma_parameter(K, G, dg, p=p_on, nu=nu))
    X0, DX = seed_averaged_delta_x(results)
    try:
        a, err = alpha_prime(X0, DX, x0_max=x0_max)
    except ValueError:
        a, err = float("nan"), float("nan")
    n_fit = int(np.sum((X0 > 0) & (X0 < x0_max) & (DX > 0)))
    firsts = [float(r.events.p[0]) for r in results if r.n_events]
    dry = [float(r.observables.dry_fraction[-1]) if r.n_events else 0.0 for r in results]
    n_ev = [int(r.n_events) for r in results]
    row = {
        "index": "" if point.index < 0 else point.index,
        "hash": info["hash"],
        "status": status if status == "complete" else ("partial" if results else "missing"),
        **{k: params[k] for k in SUMMARY_COLUMNS if k in params and k != "seeds"},
        "seeds": seeds_text(params["seeds"]),
        "n_seeds": len(params["seeds"]),
        "n_finished": statuses.count("finished"),
        "Gamma": gam,
        "p_onset": p_on,
        "p_first_flip": float(np.mean(firsts)) if firsts else float("nan"),
        "alpha_prime": a,
        "alpha_prime_err": err,
        "alpha_prime_points": n_fit,
        "dry_fraction": float(np.mean(dry)) if dry else float("nan"),
        "dry_fraction_std": float(np.std(dry)) if dry else float("nan"),
        "events": int(sum(n_ev)),
        "events_per_seed": float(np.mean(n_ev)) if n_ev else float("nan"),
        "run_time_s": float(sum(walls)),
        "stop_reasons": ";".join(sorted(set(reasons))),
    }
    return row


def summary_csv_text(rows) -> str:
    buf = StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for r in rows:
        out = []
        for c in SUMMARY_COLUMNS:
            v = r.get(c)
            out.append("" if v is None else repr(v) if isinstance(v, float) else v)
        w.writerow(out)
    return buf.getvalue()


def alpha_figure(rows, xkey, xlabel, title):
    """alpha' (with its error bars) against ``row[xkey]`` on a log axis, one curve per
    ``(K, dgamma)``; the levels 1/2 and 1 dotted."""
    import numpy as np

    from .plot import new_axes

    fig, ax = new_axes((5.6, 4.4))
    groups = {}
    for r in rows:
        x = r[xkey]
        if not (np.isfinite(x) and x > 0 and np.isfinite(r["alpha_prime"])):
            continue
        key = (r["K"], r["dgamma"])
        groups.setdefault(key, []).append((x, r["alpha_prime"], r["alpha_prime_err"]))
    for K, dg in sorted(groups):
        pts = sorted(groups[K, dg])
        x, y, e = (np.array(c, dtype=np.float64) for c in zip(*pts, strict=True))
        e = np.where(np.isfinite(e), e, 0.0)
        ax.errorbar(
            x,
            y,
            yerr=e,
            fmt="o-",
            ms=4,
            capsize=2,
            label=rf"$\tilde K$ = {K:g}, $\Delta\gamma$ = {dg:g}",
        )
    if groups:
        ax.set_xscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no point with a fitted alpha'", ha="center", transform=ax.transAxes)
    for level in (0.5, 1.0):  # conventional IP and crack-like invasion (paper, Sec. V B)
        ax.axhline(level, color="0.6", ls=":", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(r"$\alpha'$")
    ax.set_title(title, fontsize=10)
    return fig


def summarize(sweep_dir, *, out=None, x0_max: float | None = None, formats=("png", "pdf")):
    """Write ``summary.csv`` (one row per point directory, :data:`SUMMARY_COLUMNS`; the points of
    sweep.json first, in its order, then any other point directories) and the figures
    ``alpha_vs_inverse_G`` (Fig. 6 style, alpha' against 1/G) and ``alpha_vs_Gamma`` (Fig. 7
    style) into ``out`` (default ``SWEEP_DIR``; figures in ``out/figures``).

    Returns ``(csv_path, figure_paths, rows)``.
    """
    from .plot import save_figure

    sweep_dir = Path(sweep_dir)
    if not (sweep_dir / POINTS_DIR).is_dir():
        raise SpecError(f"{sweep_dir} is not a sweep directory (no {POINTS_DIR}/)")
    if x0_max is None:
        try:
            x0_max = float(json.loads((sweep_dir / SWEEP_JSON).read_text())["x0_max"])
        except (OSError, ValueError, KeyError):
            x0_max = 1.0
    listed = listed_points(sweep_dir)
    by_hash = {p.hash: p for p in listed}
    dirs = [d for d in sorted((sweep_dir / POINTS_DIR).iterdir()) if (d / POINT_JSON).is_file()]
    order = {p.hash: i for i, p in enumerate(listed)}
    dirs.sort(key=lambda d: (order.get(d.name, len(order)), d.name))
    if not dirs:
        raise SpecError(f"{sweep_dir} holds no points yet")
    rows = [point_row(d, by_hash.get(d.name), x0_max=x0_max) for d in dirs]
    out = Path(out) if out else sweep_dir
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "summary.csv"
    atomic_write(csv_path, summary_csv_text(rows).encode())
    for r in rows:
        r["1/G"] = 1.0 / r["G"] if r["G"] > 0 else float("nan")
    figs = []
    fig = alpha_figure(rows, "1/G", r"$1/\tilde G$", r"$\alpha'$ against $1/G$ (cf. Fig. 6)")
    figs += save_figure(fig, out / "figures" / "alpha_vs_inverse_G", formats)
    fig = alpha_figure(rows, "Gamma", r"$\Gamma$", r"$\alpha'$ against $\Gamma$ (cf. Fig. 7)")
    figs += save_figure(fig, out / "figures" / "alpha_vs_Gamma", formats)
    return csv_path, figs, rows
