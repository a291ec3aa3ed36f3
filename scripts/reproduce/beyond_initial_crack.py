#!/usr/bin/env python
"""Beyond the paper: the smallest cracking pressure of a layer with an initial crack.

Sec. V C of the paper argues that a layer holding an initial crack of length ``L`` can be
divided at pressures far below the onset of a pristine layer, and, for ``p << 1``, estimates the
smallest such pressure as ``p* = (K^(1/nu) gamma_D(inf) / (g_nu(G/K) L))^(nu/(nu+1))``
(:func:`jaxcrack.analytic.crack_pressure_thick_layer`), hence ``p* ~ H^(-nu/(nu+1))`` when ``L``
is a fixed fraction of the thickness ``H``.

Protocol (one lattice size ``nx x 2 nx``, so the periodic images of the crack are two depths
apart): the initial crack is a one-cell-wide directed path down to half the thickness
(:func:`jaxcrack.initial_crack`, ``L = H/2``). At a fixed pressure ``p`` the undeformed
lattice is relaxed and the flip rule applied until no interface cell is unstable
(``p_start = p_max = p``). The outcome is *divides* when a dry cell reaches 90 % of the depth,
*arrested* when the crack stops inside the layer and *heals* when every crack cell re-wets. A
bisection in ``log p`` on the fixed bracket ``[0.25, 2.5]`` gives ``p*`` (7 steps at the small
scale: 2.5 % wide); the
exponent is the least-squares slope of ``log p*`` against ``log H``, done for ``nu = 2`` and
``nu = 3/2`` (Hertz). The layers are soft (``K = G = 1``, below the hardness condition of a
pristine layer, which never cracks) so that ``p*`` stays below 1 on these small lattices.

Usage::

    python scripts/reproduce/beyond_initial_crack.py --scale small
"""

from __future__ import annotations

import json
import math
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import (
    analytic,  # noqa: E402
    initial_crack,  # noqa: E402
)

NAME = "beyond_initial_crack"
K = G = 1.0
DGAMMA = 1e-3
CRACK_FRACTION = 0.5  # initial crack depth L / H
DIVIDES_AT = 0.9  # X_max that counts as dividing the layer
P_BRACKET = (0.25, 2.5)

SCALES = {
    # sizes nx (ny = 2 nx), nu values, bisection steps after the bracket
    "smoke": dict(nx=(5, 6), nus=(2.0,), steps=2, energy_nx=(5, 6)),
    # nu = 3/2 is left out of the small set: at K = G = 1 its relaxations mostly fail to
    # converge (68 of 72 events on 9x18 at p = 0.25, 19 minutes for that one run).
    "small": dict(nx=(9, 13, 17), nus=(2.0,), steps=7, energy_nx=(9, 13, 17, 21, 25)),
    "paper": dict(
        nx=(9, 13, 17, 25, 33, 49, 65), nus=(2.0, 1.5), steps=10, energy_nx=(9, 17, 25, 33, 49, 65)
    ),
}


def outcome_at(lat, gamma, phi0, p, nu, dp):
    """Relax the cracked layer at fixed ``p`` and flip until stable: one run's record."""
    prm = jc.Params(K, G, DGAMMA, nu=nu, dp=dp)
    t = time.time()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = jc.simulate(
            lat,
            gamma,
            prm,
            initial_phi=phi0,
            start="zero",
            p_start=p,
            p_max=p,
            max_events=8 * lat.nx,
            progress=False,
        )
    x_dry = lat.centroids[res.phi > 0.5, 0]
    depth = float(x_dry.max() / lat.H) if x_dry.size else 0.0
    if depth >= DIVIDES_AT:
        kind = "divides"
    elif x_dry.size == 0:
        kind = "heals"
    else:
        kind = "arrested"
    conv = res.events.converged & res.events.p_steps_converged
    return dict(
        p=float(res.p),
        outcome=kind,
        depth=depth,
        events=int(res.n_events),
        rewetted=int(np.sum(res.events.dry == 0)),
        nonconverged=int(np.sum(~conv)),
        warnings=sum(1 for x in w if "converge" in str(x.message).lower()),
        stop_reason=res.stop_reason,
        wall_s=time.time() - t,
    )


def log_bisect(above, lo, hi, steps, what):
    """Bisection in ``log p`` for the pressure where ``above(p)`` turns True: the final
    ``(lo, hi)`` bracket. The bracket is fixed in absolute p by the caller, never placed around
    the prediction: a bracket scaled with the prediction would hand its H-dependence to the
    measurement. ``what`` names the condition in the error raised when the bracket is wrong."""
    if above(lo):
        raise RuntimeError(f"{what} already at p = {lo}, the bottom of the bracket")
    if not above(hi):
        raise RuntimeError(f"{what} not even at p = {hi}, the top of the bracket")
    for _ in range(steps):
        mid = math.sqrt(lo * hi)
        if above(mid):
            hi = mid
        else:
            lo = mid
    return lo, hi


def threshold(nx, nu, steps, args):
    """Bisection in ``log p`` for the smallest dividing pressure of an ``nx x 2nx`` layer."""
    lat = jc.TriangularLattice(nx, 2 * nx)
    gamma = jc.random_gamma(0, lat, DGAMMA)
    phi0 = initial_crack(lat, CRACK_FRACTION * lat.H)
    L = CRACK_FRACTION * lat.H
    pred = float(analytic.crack_pressure_thick_layer(K, G, L, nu=nu))
    dp = 1e-5  # the grid only rounds p_start; the runs stay at one pressure
    runs = []

    def test(p):
        # Each outcome is cached: a stopped study picks up where it was.
        key = f"nx{nx}-nu{nu:g}-p{p!r}-K{K:g}-G{G:g}-dg{DGAMMA:g}-L{CRACK_FRACTION:g}"
        cache = args.out / ".cache" / f"{NAME}-{key}.json"
        if cache.exists() and not args.no_cache:
            r = json.loads(cache.read_text())
        else:
            r = outcome_at(lat, gamma, phi0, p, nu, dp)
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(r))
        runs.append(r)
        print(
            f"  nx={nx} nu={nu:g} p={p:.4f}: {r['outcome']} (depth {r['depth']:.2f}, "
            f"{r['events']} events, {r['nonconverged']} not converged, {r['wall_s']:.0f} s)",
            flush=True,
        )
        return r["outcome"] == "divides"

    lo, hi = log_bisect(test, *P_BRACKET, steps, f"nx={nx}, nu={nu}: the crack divides")
    return dict(
        nx=nx,
        ny=2 * nx,
        H=lat.H,
        L=L,
        crack_cells=int(phi0.sum()),
        nu=nu,
        p_lo=lo,
        p_hi=hi,
        p_star=math.sqrt(lo * hi),
        p_pred=pred,
        runs=runs,
    )


def energy_crossover(nx, nu, steps=9, bracket=(0.1, 1.5)):
    """The pressure above which the divided layer has the lower energy: the Griffith side.

    Both states are relaxed from the undeformed lattice at fixed ``p`` with ``phi`` fixed: the
    initial crack (``L = H/2``) and a crack through the whole depth (``initial_crack(lattice,
    H)``, its continuation). ``J~`` (eq. J:elastic:scaled, :func:`jaxcrack.energy`) includes
    the drying cost ``gamma_m`` of the extra cells. A bisection in ``log p`` on a fixed bracket
    finds the sign change of ``J(divided) - J(cracked)``; no flip rule is involved.
    """
    import jax.numpy as jnp

    lat = jc.TriangularLattice(nx, 2 * nx)
    gamma = jc.random_gamma(0, lat, DGAMMA)
    prm = jc.Params(K, G, DGAMMA, nu=nu)
    half = jnp.asarray(initial_crack(lat, CRACK_FRACTION * lat.H))
    full = jnp.asarray(initial_crack(lat, lat.H))
    u0 = jnp.zeros((lat.num_vertices, 2))
    conv, gnorm = [], []

    def gap(p):
        E = []
        for phi in (half, full):
            u, info = jc.relax(lat, u0, phi, p, prm)
            E.append(float(jc.energy(lat, u, phi, p, gamma, prm)))
            conv.append(bool(info.converged))
            gnorm.append(float(info.grad_norm))
        return E[1] - E[0]

    t = time.time()
    lo, hi = log_bisect(
        lambda p: gap(p) < 0, *bracket, steps, f"nx={nx}, nu={nu}: the divided layer is lower"
    )
    print(f"  energy crossover nx={nx} nu={nu:g}: p in [{lo:.4f}, {hi:.4f}]", flush=True)
    return dict(
        nx=nx,
        H=lat.H,
        nu=nu,
        p_lo=lo,
        p_hi=hi,
        p_star=math.sqrt(lo * hi),
        relaxations=len(conv),
        nonconverged=int(np.sum(~np.asarray(conv))),
        max_grad_norm=max(gnorm),
        wall_s=time.time() - t,
    )


def fit_exponent(rows):
    H = np.array([r["H"] for r in rows])
    p = np.array([r["p_star"] for r in rows])
    if len(rows) < 2:
        return float("nan"), float("nan")
    A = np.vstack([np.log(H), np.ones_like(H)]).T
    coef, res, *_ = np.linalg.lstsq(A, np.log(p), rcond=None)
    n = len(rows)
    if n > 2:
        s2 = float(np.sum((np.log(p) - A @ coef) ** 2)) / (n - 2)
        err = math.sqrt(s2 / float(np.sum((np.log(H) - np.log(H).mean()) ** 2)))
    else:
        err = float("nan")
    return float(coef[0]), err


def with_slope(rows):
    """``rows`` with the fitted exponent of :func:`fit_exponent` stored on each row."""
    slope, err = fit_exponent(rows)
    for r in rows:
        r["slope"], r["slope_err"] = slope, err
    return rows


def plot(args, by_nu, energy_rows):
    fig = common.figure((5.0, 3.8))
    ax = fig.add_subplot()
    for (nu, rows), mk in zip(by_nu.items(), "os^", strict=False):
        H = np.array([r["H"] for r in rows])
        p = np.array([r["p_star"] for r in rows])
        lo = p - np.array([r["p_lo"] for r in rows])
        hi = np.array([r["p_hi"] for r in rows]) - p
        pred = np.array([r["p_pred"] for r in rows])
        (line,) = ax.plot(H, pred, "--", lw=1)
        ax.errorbar(
            H,
            p,
            yerr=[lo, hi],
            fmt=mk,
            color=line.get_color(),
            capsize=2,
            label=rf"$\nu={nu:g}$: measured (slope {rows[0]['slope']:.2f}); "
            rf"-- Sec. V C ($-{nu:g}/({nu:g}+1)={-nu / (nu + 1):.2f}$)",
        )
    for nu, rows in energy_rows.items():
        H = np.array([r["H"] for r in rows])
        p = np.array([r["p_star"] for r in rows])
        ax.plot(
            H,
            p,
            "D",
            mfc="none",
            label=rf"$\nu={nu:g}$: energy crossover (slope {rows[0]['slope']:.2f})",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("layer thickness $H$")
    ax.set_ylabel(r"dividing pressure $\tilde p^*$")
    ax.set_title(rf"initial crack $L=H/2$, $\tilde K=\tilde G={K:g}$", fontsize=9)
    ax.legend(fontsize=6.5)
    return fig


def main(argv=None):
    args = common.parse(__doc__.split("\n\n")[0], argv)
    t0 = time.time()
    cfg = SCALES[args.scale]
    by_nu = {
        nu: with_slope([threshold(nx, nu, cfg["steps"], args) for nx in cfg["nx"]])
        for nu in cfg["nus"]
    }
    energy_rows = {
        nu: with_slope([energy_crossover(nx, nu) for nx in cfg["energy_nx"]]) for nu in cfg["nus"]
    }
    fig = plot(args, by_nu, energy_rows)
    common.write_png(args, NAME, fig)
    summary = {
        str(nu): dict(
            slope=rows[0]["slope"],
            slope_err=rows[0]["slope_err"],
            predicted_slope=-nu / (nu + 1),
            p_star_over_pred=[r["p_star"] / r["p_pred"] for r in rows],
        )
        for nu, rows in by_nu.items()
    }
    data = dict(
        K=K,
        G=G,
        dgamma=DGAMMA,
        crack_fraction=CRACK_FRACTION,
        divides_at=DIVIDES_AT,
        summary=summary,
        # wall_s is this invocation (cached runs cost nothing); compute_s sums the runs.
        compute_s=sum(x["wall_s"] for rows in by_nu.values() for r in rows for x in r["runs"]),
        rows={str(nu): rows for nu, rows in by_nu.items()},
        energy_crossover={str(nu): rows for nu, rows in energy_rows.items()},
    )
    common.write_json(args, NAME, data, t0)
    for nu, rows in energy_rows.items():
        print(
            f"nu={nu}: energy crossover slope {rows[0]['slope']:.3f} +- "
            f"{rows[0]['slope_err']:.3f}, p* {[round(r['p_star'], 4) for r in rows]}"
        )
    for nu, s in summary.items():
        print(
            f"nu={nu}: slope {s['slope']:.3f} +- {s['slope_err']:.3f} "
            f"(Sec. V C: {s['predicted_slope']:.3f}); p*/pred {np.round(s['p_star_over_pred'], 3)}"
        )
    return data


if __name__ == "__main__":
    common.script_main(main)
