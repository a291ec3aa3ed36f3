#!/usr/bin/env python
"""Why no solver converged on the first S3 relaxation (issue 4; docs/benchmarks.md, S3).

Scenario S3: K = G = 1e3, dgamma = 1e-3, seed 0 (docs use 40x40; the default here is 24x24,
which shows the same behaviour in seconds). The warm start is the all-wet uniaxial state at the
onset grid pressure with the first flipped cell dry, as the driver builds it.

Parts (``--parts``, comma separated):

- ``uphill``: the first ``--iters`` iterations of plbfgs (L-BFGS, uniform-state H0) with the
  derivative-only line search used before the fix and with the Armijo test now used
  (``RelaxOptions.descent_line_search``): energy change per iteration, max|grad| and where it
  is, wet cells expanded past ``tr U = 1/b``. The old search accepts steps that *raise* J~.
- ``descent``: both variants to ``--maxiter`` (converged?, J~, iterations, evaluations), the
  lower bound of J~ (each wet cell's energy is at least ``-2 p t*/3 dV`` with
  ``t* = sqrt(2p/3K)``, each dry cell's at least 0), and the largest displacement change.
- ``minimum``: at the minimum the Armijo run reached: cells inside the C1 band ``|b tr U| <= 1``
  of g (where ``g''`` jumps from ``b/2`` to 0 at its edges), their ``b tr U`` and shear, and the
  extreme eigenvalues of the dense Hessian (only for up to ``--max-dense`` dofs).
- ``s1``: the no-regression check on S1 (40x40, K = 1e4, G = 1e3): the warm starts of the first
  ``--s1-events`` events of a ``simulate(solver="auto")`` run with the old search, each relaxed by
  ``plbfgs`` and ``auto`` with the old and the new search in this process: gradient evaluations
  and the largest tr U difference on cells that are not expanded dry cells.

Usage::

    .venv/bin/python scripts/s3_diagnosis.py                       # 24x24, uphill,descent,minimum
    .venv/bin/python scripts/s3_diagnosis.py --size 40 --parts uphill --iters 60
    .venv/bin/python scripts/s3_diagnosis.py --parts s1 --s1-events 20
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import analytic  # noqa: E402
from jaxcrack.lbfgs import lbfgs_minimize  # noqa: E402
from jaxcrack.mechanics import (  # noqa: E402
    free_to_full,
    full_to_free,
    mechanical_energy,
    strain_invariants,
)
from jaxcrack.solvers import preconditioner  # noqa: E402

# The Armijo slack of the runs (RelaxOptions.armijo_ftol).
FTOL = jc.RelaxOptions().armijo_ftol


def relax_options(solver: str, descent: bool) -> jc.RelaxOptions:
    """The relaxation options with the new (Armijo + curvature) or the old (curvature only)
    L-BFGS line search; a field of the options, so each choice compiles on its own."""
    return jc.RelaxOptions(solver, descent_line_search=descent)


def first_event(n, K, G, seed=0):
    lat = jc.TriangularLattice(n, n)
    params = jc.Params(K=K, G=G, dgamma=1e-3)
    gamma = jc.random_gamma(seed, lat, params.dgamma)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # maxiter=1: only the flip (cell, p) is wanted, not its relaxation.
        res = jc.simulate(
            lat, gamma, params, max_events=1, solver="plbfgs", maxiter=1, progress=False
        )
    p, cell = float(res.events.p[0]), int(res.events.cell[0])
    phi = np.zeros(lat.num_cells)
    phi[cell] = 1.0
    u0 = np.asarray(analytic.uniaxial_displacement(lat, p, K, G, params.nu))
    return lat, params, p, cell, phi, u0


class Problem:
    def __init__(self, lat, params, p, phi):
        self.lat, self.params, self.p, self.phi = lat, params, p, jnp.asarray(phi)

        def fun(x):
            return mechanical_energy(lat, free_to_full(lat, x), self.phi, p, params)

        self.fun = jax.jit(fun)
        self.grad = jax.grad(fun)
        self.vg = jax.value_and_grad(fun)
        self.hinv = preconditioner(lat, p, params)
        self.inv = jax.jit(lambda x: strain_invariants(lat, free_to_full(lat, x)))
        self._fun = fun

    def plbfgs(self, descent):
        vg = self.vg if descent else None
        return jax.jit(
            lambda x0, k: lbfgs_minimize(
                self.grad, x0, 1e-9, k, hinv=self.hinv, value_and_grad_fn=vg, armijo_ftol=FTOL
            )
        )


def part_uphill(pb, x0, cell, iters):
    lat, b = pb.lat, pb.params.b
    cells = np.asarray(lat.cells)
    for descent in (False, True):
        run = pb.plbfgs(descent)
        name = "Armijo + curvature" if descent else "curvature test only (old)"
        print(f"\n[uphill] plbfgs, {name}")
        E_prev, rises, worst = float(pb.fun(x0)), 0, 0.0
        for k in range(1, iters + 1):
            x, info = run(x0, k)
            E = float(pb.fun(x))
            g = np.abs(np.asarray(pb.grad(x))).reshape(-1, 2).max(1)
            v = int(g.argmax())
            tr, dev2 = map(np.asarray, pb.inv(x))
            wet_exp = int(((b * tr > 1) & (np.asarray(pb.phi) < 0.5)).sum())
            dE = E - E_prev
            if dE > 0:
                rises += 1
                worst = max(worst, dE)
            if k <= 10 or k % 10 == 0 or dE > 1e-3:
                adj = np.where((cells == v).any(1))[0]
                print(
                    f"  it {k:4d} E {E:.10f} dE {dE:+.2e} max|g| {g.max():.3g} at vertex "
                    f"(row {v // lat.ny}, col {v % lat.ny}); its cells tr U "
                    f"[{tr[adj].min():+.4f}, {tr[adj].max():+.4f}] |dev U| <= "
                    f"{np.sqrt(dev2[adj]).max():.3f}; wet cells with tr U > 1/b: {wet_exp}"
                )
            E_prev = E
        print(f"  -> {rises} of {iters} iterations raised J~, the largest rise {worst:.3g}")


def lower_bound(pb):
    K, p, dV = pb.params.K, pb.p, pb.lat.dV
    t = np.sqrt(2 * p / (3 * K))
    n_wet = int((np.asarray(pb.phi) < 0.5).sum())
    return -2.0 * p * t / 3.0 * dV * n_wet


def part_descent(pb, x0, maxiter):
    print(
        f"\n[descent] J~ >= {lower_bound(pb):.4f} (per-cell bound); warm start J~ = "
        f"{float(pb.fun(x0)):.6f}"
    )
    out = {}
    for descent in (False, True):
        t0 = time.perf_counter()
        x, info = pb.plbfgs(descent)(x0, maxiter)
        x.block_until_ready()
        tr, dev2 = map(np.asarray, pb.inv(x))
        name = "Armijo" if descent else "old"
        print(
            f"  plbfgs ({name}): converged {bool(info.converged)}, iterations "
            f"{int(info.iterations)}, grad evals {int(info.grad_evals)}, max|grad| "
            f"{float(info.grad_norm):.3g}, J~ {float(pb.fun(x)):.8f}, max|u - u0| "
            f"{float(jnp.abs(x - x0).max()):.3f}, max|dev U| {np.sqrt(dev2).max():.3f}, "
            f"{time.perf_counter() - t0:.1f} s"
        )
        out[descent] = (x, info)
    return out


def part_minimum(pb, x, max_dense):
    b = pb.params.b
    tr, dev2 = map(np.asarray, pb.inv(x))
    phi = np.asarray(pb.phi)
    band = np.abs(b * tr) <= 1
    print(
        f"\n[minimum] J~ {float(pb.fun(x)):.8f}, max|grad| {float(jnp.abs(pb.grad(x)).max()):.3g}"
    )
    print(
        f"  cells: {int((b * tr < -1).sum())} compressed (b tr U < -1), "
        f"{int(band.sum())} inside the C1 band |b tr U| <= 1 ({int((band & (phi < 0.5)).sum())}"
        f" wet), {int((b * tr > 1).sum())} expanded (b tr U > 1, "
        f"{int(((b * tr > 1) & (phi > 0.5)).sum())} dry)"
    )
    if band.any():
        q = np.quantile(b * tr[band], [0, 0.25, 0.5, 0.75, 1])
        print(
            f"  band cells: b tr U quantiles {np.round(q, 4)}, median |dev U| "
            f"{np.median(np.sqrt(dev2[band])):.3f}; closest to the kink at |b tr U| = 1: "
            f"{np.sort(np.abs(np.abs(b * tr) - 1))[:3]}"
        )
    n = x.shape[0]
    if n <= max_dense:
        t0 = time.perf_counter()
        H = np.asarray(jax.jit(jax.hessian(pb._fun))(x))
        w = np.linalg.eigvalsh(0.5 * (H + H.T))
        print(
            f"  dense Hessian ({n} dofs, {time.perf_counter() - t0:.1f} s): smallest "
            f"eigenvalues {np.round(w[:4], 5)}, largest {w[-1]:.4g}, negative {(w < 0).sum()}"
            f", condition {w[-1] / w[0]:.3g}"
        )
    else:
        print(f"  (dense Hessian skipped: {n} dofs > --max-dense {max_dense})")


def part_s1(n_events):
    lat = jc.TriangularLattice(40, 40)
    params = jc.Params(K=1e4, G=1e3, dgamma=1e-3)
    gamma = jc.random_gamma(0, lat, params.dgamma)
    # The reference trajectory is the old search's (the warm starts below come from it).
    runner = jc.Runner(
        lat,
        gamma,
        params,
        options=jc.RunOptions(max_events=n_events, snapshot_every=1, solver="auto"),
        relax_options=relax_options("auto", False),
    )
    while not runner.finished:
        runner.step()
    res = runner.results()[0]
    snaps = {s.event: s for s in res.snapshots}
    p0 = res.onset_index * float(params.dp)
    prev_u = np.asarray(analytic.uniaxial_displacement(lat, p0, params.K, params.G, params.nu))
    prev_p, prev_phi = p0, np.zeros(lat.num_cells)
    warm = []
    for k in range(res.n_events):
        pk = float(res.events.p[k])
        phi = prev_phi.copy()
        phi[int(res.events.cell[k])] = float(res.events.dry[k])
        warm.append((prev_u * (pk / prev_p) ** (1 / params.nu), phi, pk))
        s = snaps[k + 1]
        prev_u, prev_p, prev_phi = np.asarray(s.u), float(s.p), np.asarray(s.phi)
    print(
        f"\n[s1] 40x40, K = 1e4, G = 1e3, first {len(warm)} events (warm starts from the old "
        f"search's trajectory)"
    )
    rows = {}
    for descent in (False, True):
        for solver in ("plbfgs", "auto"):
            ev, conv, trs, t0 = [], [], [], time.perf_counter()
            for u0, phi, p in warm:
                u, info = jc.relax(lat, u0, phi, p, params, options=relax_options(solver, descent))
                ev.append(int(info.grad_evals))
                conv.append(bool(info.converged))
                trs.append(np.asarray(jc.volumetric_strain(lat, u)))
            rows[(descent, solver)] = (np.array(ev), np.array(conv), trs)
            print(
                f"  {solver:7s} {'new (Armijo)' if descent else 'old         '}: grad evals "
                f"median {np.median(ev):.0f}, mean {np.mean(ev):.1f}, sum {np.sum(ev)}; "
                f"converged {np.mean(conv):.3f}; {time.perf_counter() - t0:.1f} s (compile "
                f"included)"
            )
    for solver in ("plbfgs", "auto"):
        e0, _, t_old = rows[(False, solver)]
        e1, _, t_new = rows[(True, solver)]
        d = []
        for k, (_, phi, _) in enumerate(warm):
            flat = (phi > 0.5) & (t_old[k] > 1 / params.b) & (t_new[k] > 1 / params.b)
            d.append(np.abs(t_old[k] - t_new[k])[~flat].max())
        print(
            f"  {solver}: events with identical evaluation counts {(e0 == e1).sum()} of "
            f"{len(e0)}; max |tr U new - tr U old| on stiff cells {max(d):.2e}"
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=24, help="lattice is size x size (default 24)")
    ap.add_argument("--K", type=float, default=1e3)
    ap.add_argument("--G", type=float, default=1e3)
    ap.add_argument(
        "--parts",
        default="uphill,descent,minimum",
        help="comma list of uphill, descent, minimum, s1",
    )
    ap.add_argument("--iters", type=int, default=40, help="iterations traced by 'uphill'")
    ap.add_argument("--maxiter", type=int, default=20000, help="iteration cap of 'descent'")
    ap.add_argument(
        "--max-dense",
        type=int,
        default=1200,
        help="largest dof count for the dense Hessian of 'minimum'",
    )
    ap.add_argument("--s1-events", type=int, default=20)
    args = ap.parse_args(argv)
    parts = [s for s in args.parts.split(",") if s]
    print("devices", jax.devices())
    if set(parts) & {"uphill", "descent", "minimum"}:
        lat, params, p, cell, phi, u0 = first_event(args.size, args.K, args.G)
        print(
            f"S3 first event on {args.size}x{args.size}: K = {args.K:g}, G = {args.G:g}, "
            f"p = {p:.6f}, flipped cell {cell}, U_a = "
            f"{float(analytic.U_a(p, params.K, params.G, params.nu)):.5f}, b = {params.b:g}"
        )
        pb = Problem(lat, params, p, phi)
        x0 = full_to_free(lat, jnp.asarray(u0))
        if "uphill" in parts:
            part_uphill(pb, x0, cell, args.iters)
        res = None
        if "descent" in parts or "minimum" in parts:
            res = part_descent(pb, x0, args.maxiter)
        if "minimum" in parts:
            part_minimum(pb, res[True][0], args.max_dense)
    if "s1" in parts:
        part_s1(args.s1_events)


if __name__ == "__main__":
    main()
