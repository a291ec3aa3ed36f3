"""Where two solvers' runs part: are both relaxed states local minima, which is lower, and why
does the next flip differ? (issue 11, "the same physics")

Both solvers run the same seed to ``--events`` flips (the last common event; take it from
``scripts/bench_late.py``'s ``first_differing_event``). After those flips phi and the grid
pressure must be equal; then for each state: J~, max|grad|, the lowest eigenvalues of the dense
Hessian of J~ over the free dofs (not projected: a negative one would make it a saddle), and the
flip margin ``p (1 + tr U) - gamma`` of the cells each run flips next; across the states: the
largest differences of u and of tr U on wet cells.

    python scripts/bench_parting.py --case ip --events 456            # 32x32 IP-like
    python scripts/bench_parting.py --case fig2 --events 168
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack.mechanics import free_to_full, full_to_free, mechanical_energy  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_late import CASES  # noqa: E402


def run_to(lat, gamma, prm, solver, k):
    """The run's state after flips 0..k-1, and the cell and grid index of its flip k."""
    r = jc.Runner(lat, gamma, prm, options=jc.RunOptions(max_events=k + 1, solver=solver))
    while r.n_events(0) < k:
        r.step()
    state = r.state
    r.step()
    ev = r.results()[0].events
    return state, int(ev.cell[k]), int(ev.p_index[k])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="ip", choices=sorted(CASES))
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--events", type=int, required=True, help="the first differing event")
    ap.add_argument("--solvers", nargs=2, default=["auto", "auto-current"])
    a = ap.parse_args(argv)
    lat = jc.TriangularLattice(a.n, a.n)
    prm = jc.Params(**CASES[a.case])
    gamma = jc.random_gamma(0, lat, prm.dgamma)
    k = a.events
    out = {}
    for s in a.solvers:
        state, cell, p_index = run_to(lat, gamma, prm, s, k)
        out[s] = dict(state=state, next_cell=cell, next_p_index=p_index)
    A, B = (out[s]["state"] for s in a.solvers)
    same_phi = bool(np.array_equal(np.asarray(A.phi), np.asarray(B.phi)))
    same_p = int(A.p_index) == int(B.p_index)
    p = float(A.p_index) * float(prm.dp)
    phi = jnp.asarray(A.phi)

    def energy(x):
        return mechanical_energy(lat, free_to_full(lat, x), phi, p, prm)

    hess = jax.jit(jax.hessian(energy))
    grad = jax.jit(jax.grad(energy))
    wet = np.asarray(phi) == 0
    report = dict(
        case=a.case, n=a.n, events=k, same_phi=same_phi, same_p_index=same_p, p=p, runs={}
    )
    next_cells = sorted({out[s]["next_cell"] for s in a.solvers})
    for s in a.solvers:
        st = out[s]["state"]
        x = full_to_free(lat, jnp.asarray(st.u))
        w = np.linalg.eigvalsh(np.asarray(hess(x)))
        tr = np.asarray(jc.volumetric_strain(lat, jnp.asarray(st.u)))
        report["runs"][s] = dict(
            J=float(energy(x)),
            max_grad=float(jnp.max(jnp.abs(grad(x)))),
            lowest_eigenvalues=[float(v) for v in w[:3]],
            eigenvalues_below_minus_1e6=int(np.sum(w < -1e-6)),
            next_cell=out[s]["next_cell"],
            next_p_index=out[s]["next_p_index"],
            margins_of_next_cells={
                c: float(p * (1 + tr[c]) - np.asarray(gamma)[c]) for c in next_cells
            },
        )
    uA, uB = np.asarray(A.u), np.asarray(B.u)
    trA = np.asarray(jc.volumetric_strain(lat, jnp.asarray(uA)))
    trB = np.asarray(jc.volumetric_strain(lat, jnp.asarray(uB)))
    report["max_du"] = float(np.max(np.abs(uA - uB)))
    report["max_dtrU_wet"] = float(np.max(np.abs(trA - trB)[wet]))
    report["max_dtrU_all"] = float(np.max(np.abs(trA - trB)))
    sa, sb = a.solvers
    report["J_difference"] = report["runs"][sa]["J"] - report["runs"][sb]["J"]
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
