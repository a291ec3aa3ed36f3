#!/usr/bin/env python
"""Energy + gradient micro-benchmark against a memory-traffic bound (issue 4; docs/benchmarks.md).

Every variant is timed in one process, interleaved call by call, so that ratios hold on a
noisy shared machine; medians are reported.

Variants of ``value_and_grad`` of :func:`jaxcrack.mechanical_energy` in the free-vertex vector:

- ``old``: plain autodiff of the ``(M, 3)`` int64 gather ``u[cells]`` and the per-cell
  shape-gradient table (``energy.mechanical_energy_autodiff``, the implementation before);
  its backward pass is a scatter-add of ``(M, 3, 2)`` corner forces.
- ``old-int32``: the same with an int32 cell table (idea 2 alone).
- ``soa-autodiff``: six 1-D scalar gathers (x and y components apart, int32), the displacement
  gradient from two constant shape-gradient patterns, by plain autodiff (ideas 2-4); the
  backward pass is six scalar scatter-adds.
- ``new``: the same forward with the custom JVPs of ``energy.py`` (the implementation now):
  the gradient is written-out corner forces gathered over ``lattice.vertex_corners`` (no
  scatter-add; idea 1); second derivatives (HVP) are plain autodiff of the gather form.
- ``floor``: the gathers alone (six cell gathers, two vertex-corner gathers with their sums).
- ``dispatch``: a jitted ``x + 1`` on ``x`` (one call only: the per-call overhead).

Timings: one call (median of ``--reps``, dispatch included) and "in-loop" (``--inner``
evaluations chained through ``x`` inside one jitted ``fori_loop``, median of ``--loops``), as
inside a solver; HVP (``jax.jvp`` of the gradient) in-loop for ``old`` and ``new``.
Relaxation: wall time of ``jaxcrack.relax`` (plbfgs) on the first event of S1 with the old and
the new energy (``relax.mechanical_energy`` swapped while each ahead-of-time executable is
traced; calls interleaved; ``--sizes 0`` runs only this).

Usage::

    .venv/bin/python scripts/bench_energy.py --out bench_energy.json
    .venv/bin/python scripts/bench_energy.py --quick
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import analytic  # noqa: E402
from jaxcrack import mechanics as E  # noqa: E402
from jaxcrack import relaxation as relax_mod  # noqa: E402
from jaxcrack.mechanics import elastic_density, free_to_full, full_to_free  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
# The harness's bandwidth measurement, so both scripts state the bound the same way.
from bench_relax import block, copy_bandwidth, log  # noqa: E402


def loadavg():
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


# ------------------------------------------------------------------------------------------
# variants (u is (N, 2); all return the scalar mechanical energy)
# ------------------------------------------------------------------------------------------


def old_int32(lat, u, phi, p, params):
    u = jnp.where(jnp.asarray(lat.fixed_vertices)[:, None], 0.0, u)
    uc = u[jnp.asarray(lat.cells, jnp.int32)]
    D = jnp.einsum("mai,mab->mib", uc, jnp.asarray(lat.shape_gradients))
    dxx, dxy, dyx, dyy = D[:, 0, 0], D[:, 0, 1], D[:, 1, 0], D[:, 1, 1]
    tr = dxx + dyy
    dev2 = 0.5 * (dxx - dyy) ** 2 + 0.5 * (dxy + dyx) ** 2
    fe = elastic_density(tr, dev2, params.K, params.G, params.nu, params.b)
    return lat.dV * jnp.sum(fe + p * tr * (1.0 - phi))


def soa_autodiff(lat, u, phi, p, params):
    u = jnp.where(jnp.asarray(lat.fixed_vertices)[:, None], 0.0, u)
    return E._cell_sum(lat.dV, params.nu, params.b, E._corners(lat, u), phi, p, params.K, params.G)


VARIANTS = {
    "old": E.mechanical_energy_autodiff,
    "old-int32": old_int32,
    "soa-autodiff": soa_autodiff,
    "new": jc.mechanical_energy,
}


def floor_fn(lat):
    """The gathers of ``new`` alone: six cell gathers and the two vertex-corner gathers."""
    idx = [jnp.asarray(np.ascontiguousarray(lat.cells[:, a]), jnp.int32) for a in range(3)]
    inc = jnp.asarray(lat.vertex_corners)

    def f(x):
        u = free_to_full(lat, x)
        c = [u[:, k][i] for k in range(2) for i in idx]
        z = jnp.zeros((1,), x.dtype)
        out = []
        for k in range(2):
            g = jnp.concatenate(c[3 * k : 3 * k + 3] + [z])[inc]
            out.append(((g[:, 0] + g[:, 1]) + (g[:, 2] + g[:, 3])) + (g[:, 4] + g[:, 5]))
        return jnp.sum(out[0]) + jnp.sum(out[1]), full_to_free(lat, jnp.stack(out, -1))

    return f


def problem(n):
    lat = jc.TriangularLattice(n, n)
    params = jc.Params(K=1e4, G=1e3, dgamma=1e-3)
    p = 1.007
    rng = np.random.default_rng(0)
    u = np.asarray(analytic.uniaxial_displacement(lat, p, params.K, params.G, params.nu))
    u = u + 1e-5 * rng.standard_normal(u.shape)
    phi = jnp.asarray((rng.random(lat.num_cells) < 0.1).astype(np.float64))
    return lat, params, p, phi, full_to_free(lat, jnp.asarray(u))


def bound_bytes(lat):
    """The traffic bound of docs/benchmarks.md (kept as defined there) and two others."""
    N, M, Nf = lat.num_vertices, lat.num_cells, lat.num_free_vertices
    doc = dict(u=2 * N * 8, cells=3 * M * 8, shape_gradients=6 * M * 8, phi=M * 8, grad=2 * Nf * 8)
    new = dict(u=2 * N * 8, cells=3 * M * 4, vertex_corners=6 * N * 4, phi=M * 8, grad=2 * Nf * 8)
    minimal = dict(u=2 * N * 8, phi=M * 8, grad=2 * Nf * 8)
    return {k: sum(v.values()) for k, v in dict(doc=doc, new=new, minimal=minimal).items()}


def size_bench(n, reps, inner, loops):
    lat, params, p, phi, x = problem(n)

    def wrap(fn):
        return lambda x: fn(lat, free_to_full(lat, x), phi, p, params)

    funs = {k: wrap(f) for k, f in VARIANTS.items()}
    # physics check against the old implementation
    v0, g0 = jax.jit(jax.value_and_grad(funs["old"]))(x)
    check = {}
    for k, f in funs.items():
        v, g = jax.jit(jax.value_and_grad(f))(x)
        check[k] = dict(
            value_rel=float(abs(v - v0) / abs(v0)),
            grad_rel=float(jnp.max(jnp.abs(g - g0)) / jnp.max(jnp.abs(g0))),
        )

    one = {k: jax.jit(jax.value_and_grad(f)) for k, f in funs.items()}
    one["floor"] = jax.jit(floor_fn(lat))
    one["dispatch"] = jax.jit(lambda x: x + 1.0)

    def looped(vg):
        def run(x):
            def body(_, c):
                x, acc = c
                v, g = vg(x)
                return x - 1e-14 * g, acc + v

            return jax.lax.fori_loop(0, inner, body, (x, 0.0))

        return jax.jit(run)

    loop = {k: looped(jax.value_and_grad(f)) for k, f in funs.items()}
    loop["floor"] = looped(floor_fn(lat))
    v = jnp.asarray(np.random.default_rng(1).standard_normal(x.shape))
    for k in ("old", "new"):
        gfun = jax.grad(funs[k])
        loop[f"hvp-{k}"] = looped(lambda x, gfun=gfun: (0.0, jax.jvp(gfun, (x,), (v,))[1]))
    hvp_rel = float(
        jnp.max(
            jnp.abs(
                jax.jit(lambda x: jax.jvp(jax.grad(funs["new"]), (x,), (v,))[1])(x)
                - jax.jit(lambda x: jax.jvp(jax.grad(funs["old"]), (x,), (v,))[1])(x)
            )
        )
        / jnp.max(jnp.abs(jax.jit(lambda x: jax.jvp(jax.grad(funs["old"]), (x,), (v,))[1])(x)))
    )

    for f in list(one.values()) + list(loop.values()):
        block(f(x))
    load0 = loadavg()
    t_one = {k: [] for k in one}
    for _ in range(reps):
        for k, f in one.items():
            t = time.perf_counter()
            block(f(x))
            t_one[k].append(time.perf_counter() - t)
    t_loop = {k: [] for k in loop}
    for _ in range(loops):
        for k, f in loop.items():
            t = time.perf_counter()
            block(f(x))
            t_loop[k].append((time.perf_counter() - t) / inner)
    med1 = {k: float(np.median(t)) * 1e6 for k, t in t_one.items()}
    medl = {k: float(np.median(t)) * 1e6 for k, t in t_loop.items()}
    # per-rep ratio old/new, then its median (pairs were timed back to back)
    r1 = {k: float(np.median(np.asarray(t_one["old"]) / np.asarray(t_one[k]))) for k in VARIANTS}
    rl = {k: float(np.median(np.asarray(t_loop["old"]) / np.asarray(t_loop[k]))) for k in VARIANTS}
    rl["hvp"] = float(np.median(np.asarray(t_loop["hvp-old"]) / np.asarray(t_loop["hvp-new"])))
    return dict(
        vertices=lat.num_vertices,
        cells=lat.num_cells,
        bytes=bound_bytes(lat),
        one_call_us=med1,
        in_loop_us=medl,
        speedup_one_call_old_over=r1,
        speedup_in_loop_old_over=rl,
        check_vs_old=check,
        hvp_rel_vs_old=hvp_rel,
        loadavg=[load0, loadavg()],
        reps=reps,
        inner=inner,
        loops=loops,
    )


def relax_bench(rounds, quick):
    """plbfgs on the first event of S1 (40x40, K=1e4, G=1e3, dgamma=1e-3, seed 0)."""
    n = 10 if quick else 40
    lat = jc.TriangularLattice(n, n)
    params = jc.Params(K=1e4, G=1e3, dgamma=1e-3)
    gamma = jc.random_gamma(0, lat, params.dgamma)
    gtol = 1e-9
    res = jc.simulate(lat, gamma, params, max_events=1, solver="auto", gtol=gtol, progress=False)
    ev = res.events
    p0 = res.onset_index * float(params.dp)
    u_init = analytic.uniaxial_displacement(lat, p0, params.K, params.G, params.nu)
    u_init, _ = jc.relax(lat, u_init, np.zeros(lat.num_cells), p0, params, gtol=gtol)
    pk = float(ev.p[0])
    phi = np.zeros(lat.num_cells)
    phi[int(ev.cell[0])] = float(ev.dry[0])
    u0 = np.asarray(u_init) * (pk / p0) ** (1.0 / params.nu)
    impl = {"old": E.mechanical_energy_autodiff, "new": E.mechanical_energy}
    # One ahead-of-time executable per energy, each traced with its energy swapped into
    # jaxcrack.relaxation (the jit caches cleared in between); then the calls are interleaved.
    u0 = jnp.asarray(u0)
    exe = {}
    try:
        for k, f in impl.items():
            relax_mod.mechanical_energy = f
            jax.clear_caches()
            run = jax.jit(lambda u0: jc.relax(lat, u0, phi, pk, params, solver="plbfgs", gtol=gtol))
            exe[k] = run.lower(u0).compile()
    finally:
        relax_mod.mechanical_energy = E.mechanical_energy
        jax.clear_caches()
    times = {k: [] for k in impl}
    infos, us = {}, {}
    for f in exe.values():
        block(f(u0))
    for _ in range(rounds):
        for k, f in exe.items():
            t = time.perf_counter()
            u, info = block(f(u0))
            times[k].append(time.perf_counter() - t)
            infos[k] = dict(
                grad_evals=int(info.grad_evals),
                grad_norm=float(info.grad_norm),
                converged=bool(info.converged),
            )
            us[k] = np.asarray(u)
    ratio = float(np.median(np.asarray(times["old"]) / np.asarray(times["new"])))
    med = {k: float(np.median(t)) * 1e3 for k, t in times.items()}
    return dict(
        lattice=f"{n}x{n}",
        wall_ms_median=med,
        ratio_old_over_new=ratio,
        rounds=rounds,
        info=infos,
        max_du=float(np.max(np.abs(us["old"] - us["new"]))),
        loadavg=loadavg(),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes and few reps (seconds)")
    ap.add_argument("--sizes", default=None, help="comma-separated n for n x n (default 40,80)")
    ap.add_argument("--reps", type=int, default=None, help="one-call repetitions (default 400)")
    ap.add_argument("--inner", type=int, default=200, help="evaluations per fori_loop")
    ap.add_argument("--loops", type=int, default=None, help="fori_loop repetitions (default 25)")
    ap.add_argument("--no-relax", action="store_true", help="skip the relaxation comparison")
    ap.add_argument("--relax-rounds", type=int, default=31, help="interleaved relax calls")
    ap.add_argument("--out", default=None, help="write the results as JSON")
    args = ap.parse_args(argv)
    q = args.quick
    sizes = [int(s) for s in (args.sizes or ("8,12" if q else "40,80")).split(",")]
    reps = args.reps or (20 if q else 400)
    loops = args.loops or (3 if q else 25)
    inner = 10 if q else args.inner
    out = dict(jax=jax.__version__, devices=[str(d) for d in jax.devices()], cpus=os.cpu_count())
    out["loadavg_start"] = loadavg()
    big = (16 if q else 512) * 2**20
    out["bandwidth_numpy_copy_GBps"] = copy_bandwidth(big, 3 if q else 7) / 1e9
    out["copy_bytes"] = big
    out["sizes"] = {}
    for n in sizes if sizes != [0] else []:
        r = size_bench(n, reps, inner, loops)
        bw = out["bandwidth_numpy_copy_GBps"] * 1e9
        r["bound_us_dram"] = {k: b / bw * 1e6 for k, b in r["bytes"].items()}
        r["bandwidth_cache_copy_GBps"] = (
            copy_bandwidth(max(r["bytes"]["doc"], 4096), 50 if q else 2000) / 1e9
        )
        out["sizes"][f"{n}x{n}"] = r
        log(json.dumps({f"{n}x{n}": r}, indent=1))
    out["bandwidth_numpy_copy_GBps_end"] = copy_bandwidth(big, 3 if q else 7) / 1e9
    if not args.no_relax:
        out["relax"] = relax_bench(3 if q else args.relax_rounds, q)
        log(json.dumps({"relax": out["relax"]}, indent=1))
    out["loadavg_end"] = loadavg()
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
