"""Where two runs part, or sit in different relaxed states: are both states local minima, which
is lower, and why does the next flip differ? (issue 11, "the same physics")

Two modes.

*Solvers* (default). Both solvers run the same seed to ``--events`` flips (the last common
event; take it from ``scripts/bench_late.py``'s ``first_differing_event``). After those flips
phi and the grid pressure must be equal; then for each state: J~, max|grad|, the lowest
eigenvalues of the dense Hessian of J~ over the free dofs (not projected: a negative one would
make it a saddle), and the flip margin ``p (1 + tr U) - gamma`` of the cells each run flips
next; across the states: the largest differences of u and of tr U on wet cells.

*Lanes* (``--lanes B``). Seeds ``0..B-1`` run ``--events`` flips each, one after another with
the single-lane step and as one batch of the per-lane state machine (``--transitions``), with a
snapshot after every flip. Where the flips agree but a flip's margin differs by more than
``--margin-tol``, the two states it was decided in (the snapshots before it) are each relaxed
further to ``max|grad| <= 1e-12`` by Newton and compared as above, with J~ along the straight
path between them: a rise above both ends is a barrier, so two minima. (The machine's lanes
round differently from the single-lane program, since their arithmetic is batched.)

    python scripts/bench_parting.py --case ip --events 456            # 32x32 IP-like
    python scripts/bench_parting.py --case fig2 --events 168
    python scripts/bench_parting.py --n 24 --lanes 8 --events 150 --out gaps.json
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
from jaxcrack.flip_rule import interface_masks  # noqa: E402
from jaxcrack.machine import TRANSITIONS  # noqa: E402
from jaxcrack.mechanics import free_to_full, full_to_free, mechanical_energy  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_lanes import machine, same_flips, serial  # noqa: E402
from bench_late import CASES, relax_options, runner_for  # noqa: E402


def run_to(lat, gamma, prm, spec, k):
    """The run's state after flips 0..k-1, and the cell and grid index of its flip k, with the
    relaxation options ``spec`` (``solver[:field=value...]``, as in bench_late.py)."""
    r = runner_for(lat, gamma, prm, relax_options(spec), max_events=k + 1)
    while r.n_events(0) < k:
        r.step()
    state = r.state
    r.step()
    ev = r.results()[0].events
    return state, int(ev.cell[k]), int(ev.p_index[k])


def state_tools(lat, prm, phi, p):
    """``(energy, grad, hess)`` of J~ over the free dofs at fixed ``phi`` and ``p``, jitted."""

    def energy(x):
        return mechanical_energy(lat, free_to_full(lat, x), phi, p, prm)

    return jax.jit(energy), jax.jit(jax.grad(energy)), jax.jit(jax.hessian(energy))


def describe(tools, x) -> dict:
    """J~, max|grad| and the spectrum's low end (dense, not projected) of one state."""
    energy, grad, hess = tools
    w = np.linalg.eigvalsh(np.asarray(hess(x)))
    return dict(
        J=float(energy(x)),
        max_grad=float(jnp.max(jnp.abs(grad(x)))),
        lowest_eigenvalues=[float(v) for v in w[:3]],
        eigenvalues_below_minus_1e6=int(np.sum(w < -1e-6)),
        eigenvalues_within_1e6_of_zero=int(np.sum(np.abs(w) < 1e-6)),
    )


def path_profile(energy, xa, xb, points=41) -> dict:
    """J~ on the straight path ``(1 - t) xa + t xb``: the rise of its maximum above the higher
    end (``> 0``: a barrier between the two states) and where it is."""
    ts = np.linspace(0.0, 1.0, points)
    js = np.array([float(energy((1 - t) * xa + t * xb)) for t in ts])
    return dict(
        barrier_above_higher_end=float(js.max() - max(js[0], js[-1])),
        t_of_max=float(ts[int(np.argmax(js))]),
    )


def solvers_mode(a, lat, prm):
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
    tools = state_tools(lat, prm, phi, p)
    wet = np.asarray(phi) == 0
    report = dict(
        case=a.case, n=a.n, events=k, same_phi=same_phi, same_p_index=same_p, p=p, runs={}
    )
    next_cells = sorted({out[s]["next_cell"] for s in a.solvers})
    for s in a.solvers:
        st = out[s]["state"]
        tr = np.asarray(jc.volumetric_strain(lat, jnp.asarray(st.u)))
        report["runs"][s] = dict(
            **describe(tools, full_to_free(lat, jnp.asarray(st.u))),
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
    xa, xb = (full_to_free(lat, jnp.asarray(s.u)) for s in (A, B))
    report["path"] = path_profile(tools[0], xa, xb)
    report["tightened"] = tightened(lat, prm, gamma, phi, p, tools, {sa: A.u, sb: B.u})
    return report


def tightened(lat, prm, gamma, phi, p, tools, states) -> dict:
    """Each state relaxed further by Newton to ``max|grad| <= 1e-12``: whether they then meet
    (one minimum reached from two sides of a flat valley) or stay apart (two minima), and which
    wet interface cell has the largest margin ``p (1 + tr U) - gamma`` in it)."""
    wet_if = np.asarray(interface_masks(lat, phi)[0])
    out, xs = {}, []
    for name, u in states.items():
        u2, info = jc.relax(
            lat, jnp.asarray(u), phi, p, prm, solver="newton", gtol=1e-12, maxiter=200
        )
        x = full_to_free(lat, u2)
        xs.append(x)
        m = np.where(wet_if, np.asarray(jc.margins(lat, u2, p, gamma)), -np.inf)
        out[name] = dict(
            converged=bool(info.converged),
            **describe(tools, x),
            most_unstable_cell=int(np.argmax(m)),
            its_margin=float(m.max()),
        )
    out["max_du"] = float(jnp.max(jnp.abs(xs[0] - xs[1])))
    out["path"] = path_profile(tools[0], xs[0], xs[1])
    return out


def lanes_mode(a, lat, prm):
    gammas = jnp.stack([jc.random_gamma(s, lat, prm.dgamma) for s in range(a.lanes)])
    opts = jc.RunOptions(
        max_events=a.events, solver=a.solvers[0], p_search=a.p_search, snapshot_every=1
    )
    singles, _ = serial(lat, gammas, prm, opts)
    batch, _, _ = machine(lat, gammas, prm, opts, transitions=a.transitions)
    report = dict(
        case=a.case,
        n=a.n,
        lanes=a.lanes,
        events=a.events,
        solver=a.solvers[0],
        p_search=a.p_search,
        transitions=a.transitions,
        margin_tol=a.margin_tol,
        per_lane=[],
        gaps=[],
    )
    for b, (rs, rm) in enumerate(zip(singles, batch, strict=True)):
        es, em = rs.events, rm.events
        same, _ = same_flips(rs, rm)
        dm = np.abs(es.margin - em.margin) if same else None
        report["per_lane"].append(
            dict(lane=b, same_flips=same, max_margin_diff=None if dm is None else float(dm.max()))
        )
        if dm is None:
            continue
        # Flip 0 is decided in the start state, the same in both.
        for k in np.flatnonzero(dm[1:] > a.margin_tol) + 1:
            # Flip k is decided in the state relaxed after flip k - 1 (pressure steps on top
            # where p_index rose): the snapshot after k flips.
            sa, sm = rs.snapshots[k - 1], rm.snapshots[k - 1]
            phi, p = jnp.asarray(sa.phi), float(sa.p)
            rec = dict(
                lane=b,
                event=int(k),
                margin_diff=float(dm[k]),
                flip_margin=float(es.margin[k]),
                pressure_steps_before=int(es.p_index[k] - es.p_index[k - 1]),
                dry_cells=int(np.sum(np.asarray(phi) > 0.5)),
            )
            if rec["pressure_steps_before"] == 0:  # else decided past the snapshot's p
                tools = state_tools(lat, prm, phi, p)
                xs = []
                for s in (sa, sm):
                    u, info = jc.relax(
                        lat,
                        jnp.asarray(s.u),
                        phi,
                        p,
                        prm,
                        solver="newton",
                        gtol=1e-12,
                        maxiter=200,
                    )
                    xs.append(full_to_free(lat, u))
                    rec.setdefault("tightened_converged", []).append(bool(info.converged))
                wet_if = np.asarray(interface_masks(lat, phi)[0])
                s_a, s_m = (
                    np.asarray(jc.margins(lat, free_to_full(lat, x), p, gammas[b])) for x in xs
                )
                rec.update(
                    serial=describe(tools, xs[0]),
                    machine=describe(tools, xs[1]),
                    J_machine_minus_serial=float(tools[0](xs[1]) - tools[0](xs[0])),
                    max_du=float(jnp.max(jnp.abs(xs[0] - xs[1]))),
                    wet_interface_margin_diff=float(np.max(np.abs(s_a - s_m)[wet_if])),
                    path=path_profile(tools[0], xs[0], xs[1]),
                )
            report["gaps"].append(rec)
            print(json.dumps(rec), flush=True)
    return report


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default="ip", choices=sorted(CASES))
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--events", type=int, required=True, help="the first differing event")
    ap.add_argument(
        "--solvers",
        nargs="+",
        default=None,
        help=(
            "two specs solver[:field=value...] (default: auto auto-current); with --lanes "
            "one solver name (default: auto)"
        ),
    )
    ap.add_argument("--lanes", type=int, default=None, help="seeds: serial against the machine")
    ap.add_argument("--transitions", default="lanes", choices=TRANSITIONS)
    ap.add_argument("--p-search", default="step", choices=jc.P_SEARCHES)
    ap.add_argument("--margin-tol", type=float, default=1e-8)
    ap.add_argument("--out", type=Path, default=None, help="also write the report here")
    a = ap.parse_args(argv)
    if a.solvers is None:
        a.solvers = ["auto", "auto-current"] if a.lanes is None else ["auto"]
    if len(a.solvers) != (2 if a.lanes is None else 1):
        ap.error("--solvers: two solvers to compare, or one with --lanes")
    if a.lanes is not None and a.lanes < 1:
        ap.error(f"--lanes: at least 1, got {a.lanes}")
    if a.events < 1:
        ap.error(f"--events: at least 1, got {a.events}")
    lat = jc.TriangularLattice(a.n, a.n)
    prm = jc.Params(**CASES[a.case])
    report = solvers_mode(a, lat, prm) if a.lanes is None else lanes_mode(a, lat, prm)
    text = json.dumps(report, indent=1)
    print(text)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    return report


if __name__ == "__main__":
    main()
