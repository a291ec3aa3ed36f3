"""What one piece of ``auto-current``'s relaxation costs, in gradients of J~ (issue 11).

At the state of a run-directory checkpoint (or, without one, the all-wet uniaxial state):
one gradient, the element Hessians, the block-Cholesky factorisation of the current stiffness
and one solve with it (the preconditioner of every L-BFGS iteration), and SciPy's SuperLU
factorisation and solve of the same matrix; medians of repeated calls in this process. Run it
pinned to one core with one XLA thread, as docs/benchmarks.md does.

    python scripts/bench_precond.py --checkpoint RUNDIR/checkpoints/ckpt-000002530.npz
    python scripts/bench_precond.py --n 32          # the all-wet state of a 32x32 lattice
"""

from __future__ import annotations

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack import blockchol  # noqa: E402
from jaxcrack.mechanics import full_to_free  # noqa: E402
from jaxcrack.newton import _free_dof_pattern  # noqa: E402
from jaxcrack.relaxation import problem  # noqa: E402
from jaxcrack.solvers import hess_blocks  # noqa: E402


def median_s(fn, *args, reps):
    """Median wall seconds of ``fn(*args)`` (JAX or host), after one call that compiles."""
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", help="a checkpoint .npz of a run directory")
    ap.add_argument("--n", type=int, default=80, help="lattice size (n x n) of the checkpoint")
    ap.add_argument("--K", type=float, default=1e5)
    ap.add_argument("--G", type=float, default=2e4)
    ap.add_argument("--dgamma", type=float, default=1e-3)
    ap.add_argument("--ridge", type=float, default=jc.RelaxOptions().stiffness_ridge)
    args = ap.parse_args(argv)
    lat = jc.TriangularLattice(args.n, args.n)
    params = jc.Params(args.K, args.G, args.dgamma)
    if args.checkpoint:
        ck = np.load(args.checkpoint)
        u, phi, p = jnp.asarray(ck["u"]), jnp.asarray(ck["phi"]), float(ck["p"])
    else:
        p = 1.0
        u = jc.analytic.uniaxial_displacement(lat, p, args.K, args.G)
        phi = jnp.zeros(lat.num_cells)
    pb = problem(lat, phi, jnp.asarray(p), params)
    x = full_to_free(lat, u)
    grad = jax.jit(pb.grad_fn)
    blocks = jax.jit(hess_blocks(lat, params))
    factor = jax.jit(lambda k: blockchol.factorize(lat, k, args.ridge))
    solve = jax.jit(lambda f, q: blockchol.apply_inverse(lat, f, q))
    g = grad(x)
    k = blocks(x)
    f = factor(k)
    t = {
        "grad": median_s(grad, x, reps=50),
        "hess_blocks": median_s(blocks, x, reps=20),
        "blockchol_factor": median_s(factor, k, reps=5),
        "blockchol_solve": median_s(solve, f, g, reps=30),
    }
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    rows, cols = _free_dof_pattern(lat)
    keep = (rows >= 0) & (cols >= 0)
    n = x.size
    A = sp.csc_matrix((np.asarray(k).reshape(-1, 36)[keep], (rows[keep], cols[keep])), (n, n))
    A = A + sp.identity(n, format="csc") * (args.ridge * A.diagonal().max())
    lu = spla.splu(A)
    gn = np.asarray(g)
    t["superlu_factor"] = median_s(spla.splu, A, reps=5)
    t["superlu_solve"] = median_s(lu.solve, gn, reps=30)
    y = lu.solve(gn)
    d = np.asarray(solve(f, g))
    rec = {
        "lattice": [args.n, args.n],
        "state": args.checkpoint or "all-wet uniaxial",
        "ms": {key: 1e3 * v for key, v in t.items()},
        "in_grads": {key: v / t["grad"] for key, v in t.items()},
        "solve_rel_diff_blockchol_superlu": float(np.max(np.abs(y - d)) / np.max(np.abs(y))),
    }
    print(json.dumps(rec, indent=1))
    return rec


if __name__ == "__main__":
    main()
