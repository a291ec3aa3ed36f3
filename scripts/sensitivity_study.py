#!/usr/bin/env python
"""Sensitivity of the drying and cracking pressures to the elastic moduli (docs/sensitivity.md).

Over a grid of ``(K, G)`` (``K`` log-spaced, ``G/K`` linear) on one lattice with one fixed
disorder ``gamma`` this maps, with exact gradients from :mod:`jaxcrack.sensitivity`:

- ``p_onset``: the onset pressure of the fresh layer, ``p (1 + U_a(p)) = gamma_min`` (eqs. air
  invasion condition and Ua) with ``gamma_min`` the smallest resistance among the top cells of
  this lattice, i.e. the pressure of the first flip on continuous ``p``;
- ``p_next``: the next-event pressure after the first crack step (the first flip, of the top
  cell with ``gamma_min``, relaxed at ``p_onset``): the smallest ``p >= p_onset`` at which an
  interface cell becomes unstable on the relaxed branch. Where a cell is unstable right after
  the flip (an avalanche at fixed ``p``, ``immediate``), ``p_next = p_onset``;
- ``Gamma``: the Griffith-like parameter of eq. (Gamma) at the paper's onset pressure
  (``gamma_min = 1 - dgamma``).

The first flipped cell depends on ``gamma`` only, so the whole grid is one ``jax.vmap`` of one
``jax.jacfwd`` under one ``jax.jit``. The gradients are drawn as arrows (steepest ascent in the
plotted coordinates ``log10 K`` and ``G/K``, normalised by the axis spans, so they must cross the
contour lines at right angles) over filled contours. A central-difference check of the
``p_next`` gradient at the grid centre is written with the table.

Usage::

    .venv/bin/python scripts/sensitivity_study.py --out sensitivity_out           # 12x12, 5x5
    .venv/bin/python scripts/sensitivity_study.py --out sensitivity_out --quick   # 6x6, 3x3

Writes ``sensitivity.png``/``.pdf`` (the figure), ``sensitivity.csv`` (all values and
gradients) and ``sensitivity.md`` (a short table) to ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import analytic  # noqa: E402
from jaxcrack import sensitivity as S  # noqa: E402

COLUMNS = [
    "K",
    "G",
    "G_over_K",
    "p_onset",
    "dp_onset_dK",
    "dp_onset_dG",
    "p_next_first",
    "dp_next_first_dK",
    "dp_next_first_dG",
    "immediate_first",
    "avalanche_flips",
    "avalanche_depth",
    "p_next",
    "dp_next_dK",
    "dp_next_dG",
    "next_cell",
    "Gamma",
    "dGamma_dK",
    "dGamma_dG",
    "converged",
]


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="sensitivity_out", help="output folder")
    ap.add_argument("--quick", action="store_true", help="6x6 lattice, 3x3 grid (smoke test)")
    ap.add_argument("--nx", type=int, default=12)
    ap.add_argument("--ny", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dgamma", type=float, default=1e-3)
    ap.add_argument("--nK", type=int, default=5, help="grid points in K (log-spaced)")
    ap.add_argument("--nr", type=int, default=5, help="grid points in G/K (linear)")
    ap.add_argument("--K-range", type=float, nargs=2, default=(1e3, 1e5))
    ap.add_argument("--r-range", type=float, nargs=2, default=(0.02, 0.5))
    ap.add_argument("--solver", default="plbfgs", help="relaxation solver (see jaxcrack.relax)")
    ap.add_argument("--gtol", type=float, default=1e-11)
    ap.add_argument("--maxiter", type=int, default=5000)
    ap.add_argument(
        "--max-avalanche", type=int, default=None, help="cap on flips at p_onset (default M/4)"
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.nx, args.ny, args.nK, args.nr = 6, 6, 3, 3
    if args.nK * args.nr < 8:
        ap.error("the grid needs at least 8 points (the FD check rides in one batch)")
    return args


class Study:
    """The jitted, vmapped stages of the study for one lattice and disorder."""

    def __init__(self, lat, gamma, args):
        self.lat, self.gamma, self.dgamma = lat, gamma, args.dgamma
        self.opts = dict(solver=args.solver, gtol=args.gtol, maxiter=args.maxiter)
        top, g = np.asarray(lat.top_cells), np.asarray(gamma)
        self.m0 = int(np.argmin(np.where(top, g, np.inf)))  # the first flip of the uniform state
        self.gamma_min = float(g[self.m0])
        self.phi1 = jnp.zeros(lat.num_cells).at[self.m0].set(1.0)
        self.max_avalanche = args.max_avalanche or lat.num_cells // 4
        self.closed = jax.jit(jax.vmap(jax.jacfwd(self._closed, argnums=(0, 1), has_aux=True)))
        self.first = jax.jit(jax.vmap(self._first_flip))
        self.avalanche = jax.jit(jax.vmap(self._avalanche))
        self.next = jax.jit(
            jax.vmap(jax.jacfwd(self._next, argnums=(0, 1), has_aux=True), in_axes=(0, 0, 0, 0))
        )

    def params(self, K, G):
        return jc.Params(K, G, self.dgamma)

    def onset(self, K, G):
        return S.onset_pressure(K, G, gamma_min=self.gamma_min)

    def _closed(self, K, G):
        v = jnp.stack([self.onset(K, G), S.gamma_parameter(K, G, self.dgamma)])
        return v, v

    def _first_flip(self, K, G):
        """The relaxed state right after the first flip, at p_onset (primal only)."""
        p0 = self.onset(K, G)
        ua = analytic.uniaxial_displacement(self.lat, p0, K, G)
        u, info = S.relaxed_state(
            self.lat, ua, self.phi1, p0, self.params(K, G), return_info=True, **self.opts
        )
        return u, info.converged

    def _avalanche(self, K, G, u):
        """Flip the most unstable cell and relax, at p_onset, until no cell is unstable."""
        lat, gamma, p0, prm = self.lat, self.gamma, self.onset(K, G), self.params(K, G)

        def cond(c):
            u, phi, n, more, conv = c
            return more & (n < self.max_avalanche)

        def body(c):
            u, phi, n, more, conv = c
            phi, _, flipped = S.flip_cell(lat, u, phi, p0, gamma)
            u, info = S.relaxed_state(lat, u, phi, p0, prm, return_info=True, **self.opts)
            more = S.flip_cell(lat, u, phi, p0, gamma)[2]
            return u, phi, n + flipped.astype(n.dtype), more, conv & info.converged

        more0 = S.flip_cell(lat, u, self.phi1, p0, gamma)[2]
        c = (u, self.phi1, jnp.array(1), more0, jnp.array(True))
        u, phi, n, more, conv = jax.lax.while_loop(cond, body, c)
        depth = jnp.max(jnp.where(phi > 0.5, jnp.asarray(lat.centroids[:, 0]), 0.0)) / lat.H
        return u, phi, n, depth, conv & ~more

    def _next(self, K, G, u, phi):
        """The next-event pressure from the relaxed state (u, phi) at p_onset; d/d(K, G)."""
        ev = S.next_event_pressure(
            self.lat, u, phi, self.onset(K, G), self.gamma, self.params(K, G), **self.opts
        )
        aux = dict(p=ev.p, immediate=ev.immediate, cell=ev.cell, ok=ev.found & ev.converged)
        return ev.p, aux


def run(args):
    lat = jc.TriangularLattice(args.nx, args.ny)
    gamma = jc.random_gamma(args.seed, lat, args.dgamma)
    st = Study(lat, gamma, args)
    Ks = np.geomspace(*args.K_range, args.nK)
    rs = np.linspace(*args.r_range, args.nr)
    KK, RR = np.meshgrid(Ks, rs, indexing="ij")
    GG = RR * KK
    K, G = jnp.asarray(KK.ravel()), jnp.asarray(GG.ravel())
    times = {}

    def timed(name, fn, *a):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*a))
        times[name] = time.perf_counter() - t0
        return out

    (c_dK, c_dG), c_val = timed("closed forms", st.closed, K, G)
    u1, conv1 = timed("first flip", st.first, K, G)
    phi1 = jnp.broadcast_to(st.phi1, (K.shape[0], lat.num_cells))
    (n1_dK, n1_dG), first = timed("next event after the first flip", st.next, K, G, u1, phi1)
    u_av, phi_av, n_av, depth, conv_av = timed("avalanche", st.avalanche, K, G, u1)
    (n_dK, n_dG), nxt = timed("next event after the avalanche", st.next, K, G, u_av, phi_av)

    shape = (args.nK, args.nr)

    def r(a):
        return np.asarray(a).reshape(shape)

    res = dict(
        lat=lat, m0=st.m0, gamma_min=st.gamma_min, Ks=Ks, rs=rs, KK=KK, GG=GG, times=times,
        p_onset=r(c_val[:, 0]), dp_onset_dK=r(c_dK[:, 0]), dp_onset_dG=r(c_dG[:, 0]),
        Gamma=r(c_val[:, 1]), dGamma_dK=r(c_dK[:, 1]), dGamma_dG=r(c_dG[:, 1]),
        p_next_first=r(first["p"]), dp_next_first_dK=r(n1_dK), dp_next_first_dG=r(n1_dG),
        immediate_first=r(first["immediate"]),
        avalanche_flips=r(n_av), avalanche_depth=r(depth),
        p_next=r(nxt["p"]), dp_next_dK=r(n_dK), dp_next_dG=r(n_dG), next_cell=r(nxt["cell"]),
        converged=r(conv1 & first["ok"] & conv_av & nxt["ok"] & ~nxt["immediate"]),
    )  # fmt: skip

    # Central-difference check of the p_next gradient at the grid centre, holding the
    # avalanche's phi fixed: 5-point stencil, relative step 1e-3 (truncation ~1e-12). The eight
    # evaluations ride in one batch of the grid's size, so the compiled program is reused.
    i = (args.nK // 2) * args.nr + args.nr // 2
    Kc, Gc, h = float(K[i]), float(G[i]), 1e-3
    steps = jnp.array([2, 1, -1, -2]) * h
    one = jnp.ones(4)
    Kb = jnp.full_like(K, Kc).at[:8].set(Kc * jnp.concatenate([1 + steps, one]))
    Gb = jnp.full_like(G, Gc).at[:8].set(Gc * jnp.concatenate([one, 1 + steps]))
    ub = jnp.broadcast_to(u_av[i], u_av.shape)
    phib = jnp.broadcast_to(phi_av[i], phi_av.shape)
    pb = np.asarray(timed("FD check", st.next, Kb, Gb, ub, phib)[1]["p"])

    def fd5(f, x):
        return (-f[0] + 8 * f[1] - 8 * f[2] + f[3]) / (12 * h * x)

    fd = (fd5(pb[:4], Kc), fd5(pb[4:8], Gc))
    ad = (float(n_dK[i]), float(n_dG[i]))
    rel = [abs(a / b - 1) for a, b in zip(ad, fd, strict=True)]
    res["check"] = dict(K=Kc, G=Gc, ad=ad, fd=fd, rel=rel)
    return res


def write_table(res, args, out: Path):
    shape = res["KK"].shape
    rows = []
    for i in range(shape[0]):
        for j in range(shape[1]):
            row = {}
            for c in COLUMNS:
                if c == "K":
                    row[c] = float(res["KK"][i, j])
                elif c == "G":
                    row[c] = float(res["GG"][i, j])
                elif c == "G_over_K":
                    row[c] = float(res["rs"][j])
                else:
                    v = res[c][i, j]
                    row[c] = (
                        int(v)
                        if np.issubdtype(np.asarray(v).dtype, np.integer)
                        or isinstance(v, (bool, np.bool_))
                        else float(v)
                    )
            rows.append(row)
    with open(out / "sensitivity.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})

    dg = args.dgamma
    lines = [
        f"# Sensitivity study: {args.nx}x{args.ny} lattice, seed {args.seed}, "
        f"dgamma = {dg:g}, solver {args.solver}, gtol {args.gtol:g}",
        "",
        f"First flip: top cell {res['m0']} (gamma_min = {res['gamma_min']:.9f}) at p_onset. "
        "Crack step: that flip and the avalanche it triggers at p_onset (`flips`, deepest dry "
        "cell `depth`/H). `p_next`: the next-event pressure after the crack step (at its fixed "
        "phi). Pressures in units of dgamma, elasticities `K dp/dK`, `G dp/dG` in units of "
        "dgamma. `imm.`: a cell was unstable right after the first flip alone, i.e. the crack "
        "step is an avalanche.",
        "",
        "| K | G/K | (p_on-1)/dg | K dp_on/dK | G dp_on/dG | imm. | flips | depth "
        "| (p_next-p_on)/dg | K dp_next/dK | G dp_next/dG | Gamma | K dGamma/dK | G dGamma/dG |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        flag = "" if r["converged"] else " (!)"
        lines.append(
            f"| {r['K']:.3g} | {r['G_over_K']:.3g} | {(r['p_onset'] - 1) / dg:.3f} "
            f"| {r['K'] * r['dp_onset_dK'] / dg:.3f} | {r['G'] * r['dp_onset_dG'] / dg:.3f} "
            f"| {'yes' if r['immediate_first'] else 'no'} | {r['avalanche_flips']} "
            f"| {r['avalanche_depth']:.2f} "
            f"| {(r['p_next'] - r['p_onset']) / dg:.3f}{flag} "
            f"| {r['K'] * r['dp_next_dK'] / dg:.3f} | {r['G'] * r['dp_next_dG'] / dg:.3f} "
            f"| {r['Gamma']:.3g} | {r['K'] * r['dGamma_dK']:.3g} | {r['G'] * r['dGamma_dG']:.3g} |"
        )
    c = res["check"]
    t = ", ".join(f"{k} {v:.1f} s" for k, v in res["times"].items())
    lines += [
        "",
        f"Central-difference check of dp_next at K = {c['K']:.4g}, G = {c['G']:.4g} (5-point, "
        f"relative step 1e-3, phi fixed): AD ({c['ad'][0]:.10e}, {c['ad'][1]:.10e}), FD "
        f"({c['fd'][0]:.10e}, {c['fd'][1]:.10e}), relative differences {c['rel'][0]:.1e}, "
        f"{c['rel'][1]:.1e}.",
        "",
        f"Timings ({len(rows)} grid points per jit(vmap(...)) call, compilation included): {t}. "
        "(!) marks points where a relaxation or the root did not converge, or the avalanche hit "
        "its cap.",
        "",
    ]
    (out / "sensitivity.md").write_text("\n".join(lines))
    return rows


def plot(res, args, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxcrack.plot import save_figure

    dg = args.dgamma
    K, G = res["KK"], res["GG"]
    x = np.log10(K)
    y = np.broadcast_to(res["rs"][None, :], K.shape)
    ok = res["converged"].astype(bool)
    ln10 = math.log(10)
    # Displayed quantities and their derivatives with respect to K and G.
    panels = [
        ("(p_onset - 1)/dgamma", (res["p_onset"] - 1) / dg, res["dp_onset_dK"] / dg,
         res["dp_onset_dG"] / dg, np.ones_like(ok)),
        ("(p_next - p_onset)/dgamma after the first crack step",
         (res["p_next"] - res["p_onset"]) / dg,
         (res["dp_next_dK"] - res["dp_onset_dK"]) / dg,
         (res["dp_next_dG"] - res["dp_onset_dG"]) / dg, ok),
        ("log10 Gamma", np.log10(res["Gamma"]), res["dGamma_dK"] / (res["Gamma"] * ln10),
         res["dGamma_dG"] / (res["Gamma"] * ln10), np.ones_like(ok)),
    ]  # fmt: skip
    Lx, Ly = np.ptp(x), np.ptp(y)

    def edges(c):
        c = np.asarray(c, float)
        mid = 0.5 * (c[1:] + c[:-1])
        return np.concatenate([[2 * c[0] - mid[0]], mid, [2 * c[-1] - mid[-1]]])

    xe, ye = edges(x[:, 0]), edges(y[0])
    # The plotted box: the grid plus a margin, with G/K kept positive (Gamma diverges at G = 0).
    xlim = (x.min() - 0.08 * Lx, x.max() + 0.08 * Lx)
    ylim = (max(y.min() - 0.08 * Ly, 0.5 * y.min()), y.max() + 0.08 * Ly)
    fig, axes = plt.subplots(1, 3, figsize=(15, 5), constrained_layout=True)
    for k, (ax, (title, F, FK, FG, valid)) in enumerate(zip(axes, panels, strict=True)):
        F = np.where(valid, F, np.nan)
        # Chain rule to the plotted coordinates x = log10 K, y = G/K (K = 10^x, G = y K).
        Fx = ln10 * (K * FK + G * FG)
        Fy = K * FG
        # Steepest ascent in axes-normalised coordinates, drawn back in data units.
        U, V = Lx * Fx, Ly * Fy
        n = np.hypot(U, V)
        good = valid & (n > 0) & np.isfinite(n)
        n = np.where(good, n, 1.0)
        U, V = 0.12 * Lx * U / n, 0.12 * Ly * V / n
        if k == 1:
            # The crack step (phi) differs between grid points, so p_next is only piecewise
            # smooth across the grid: one colour per point, no interpolated contours.
            pc = ax.pcolormesh(xe, ye, F.T, cmap="viridis", shading="flat")
            fig.colorbar(pc, ax=ax, shrink=0.8)
            flips = res["avalanche_flips"]
            for xi, yi, nf in zip(x.ravel(), y.ravel(), flips.ravel(), strict=True):
                ax.annotate(str(nf), (xi, yi), xytext=(5, 5), textcoords="offset points",
                            fontsize=8, color="w")  # fmt: skip
            if (~ok).any():
                ax.plot(x[~ok], y[~ok], "rx", ms=10, label="not converged")
                ax.legend(loc="upper right", fontsize=8)
        else:
            # Closed forms: contours from a fine grid over the whole plotted box.
            xf, yf = np.meshgrid(np.linspace(*xlim, 81), np.linspace(*ylim, 81), indexing="ij")
            Kf, Gf = 10.0**xf, yf * 10.0**xf
            if k == 0:
                Ff = (np.asarray(S.onset_pressure(Kf, Gf, gamma_min=res["gamma_min"])) - 1) / dg
            else:
                Ff = np.log10(np.asarray(S.gamma_parameter(Kf, Gf, dg)))
            cs = ax.contourf(xf, yf, Ff, levels=12, cmap="viridis")
            ax.contour(xf, yf, Ff, levels=cs.levels, colors="k", linewidths=0.4)
            fig.colorbar(cs, ax=ax, shrink=0.8)
        ax.quiver(
            x[good], y[good], U[good], V[good], angles="xy", scale_units="xy", scale=1,
            pivot="middle", color="w", edgecolor="k", linewidth=0.5, width=0.008,
        )  # fmt: skip
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_xlabel("log10 K")
        ax.set_ylabel("G/K")
        ax.set_title(title, fontsize=10)
        ax.set_box_aspect(1)
    fig.suptitle(
        f"{args.nx}x{args.ny} lattice, seed {args.seed}, dgamma = {dg:g}. Arrows: exact "
        "gradients (steepest ascent in the plotted axes). Numbers: flips in the crack step."
    )
    return save_figure(fig, out / "sensitivity")


def main(argv=None):
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = run(args)
    write_table(res, args, out)
    paths = plot(res, args, out)
    print((out / "sensitivity.md").read_text())
    print("wrote", ", ".join(str(p) for p in [*paths, out / "sensitivity.csv"]))
    print(f"total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
