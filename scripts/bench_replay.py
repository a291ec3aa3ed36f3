"""Replay the flips of a run with other relaxation options: the relaxation cost on the same flips.

Free runs with two solvers part once a relaxation reaches another local minimum, and from then
on their costs compare trajectories, not solvers (docs/benchmarks.md, "Refreshing the current
stiffness when L-BFGS crawls": two 80x80 runs cost 89,931 against 236,813 evaluations before
they parted, and 426,112 against 293,901 after). This harness holds the flips fixed: from a
checkpoint of a run directory it imposes the run's own flips (cell, new value, grid pressure)
one after another and relaxes with ``jaxcrack.relax`` for each spec (a solver name with
optional ``:field=value`` pairs of :class:`jaxcrack.RelaxOptions`, as in
``scripts/bench_late.py``). Where the grid pressure rose before a flip, every grid pressure in
between is relaxed from the scaled state, as the stepping search of ``jaxcrack.step.advance``
does, so with the run's own options the replay repeats the run's relaxations.

Reported per spec: wall time (the first relaxation, which compiles, apart), evaluations,
median evaluations per flip, unconverged relaxations, block-Cholesky factorisations (counted by
a host callback around :func:`jaxcrack.blockchol.factorize`, so the count includes every
stage), and per event (event, wall s, iterations, evaluations, factorisations, max|grad|,
converged). For every spec after the first, each event also reports how far its relaxed state
is from the first spec's: the largest difference of the margins of the wet interface cells
(those decide the next flip; ``u`` itself is not unique where vertices touch only expanded dry
cells), of ``J~``, and whether the next flip candidate is the same. Every event also checks
the run's own decision in the spec's state: whether the run's flip is the flip candidate of
the state relaxed before it (and nothing was unstable at the grid pressures the run stepped
past), with the candidate's and the flip's margins; the events where it is not are listed.
Each spec runs in this process one after another; run it pinned to one core.

The flips come from the newest checkpoint of ``--flips`` (default: RUN), or with ``--events``
from a run's ``events.csv`` (it holds every event, also those after the newest checkpoint).
A long replay is resumable: ``--save-state FILE`` writes the replayed state after every
event, and ``--resume-state FILE`` (same spec) goes on from it where a checkpoint is far back.

    python scripts/bench_replay.py RUNDIR --start 2281 --stop 2341 \\
        --solvers auto-current:crawl_refresh=0 auto-current --out replay.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
# The Newton stages call SciPy through jax.pure_callback, and this harness adds a debug callback
# around every factorisation. With the CPU client's asynchronous dispatch, a second spec's
# program in the same process hung at 0 % CPU inside the SuperLU callback, on the conversion of
# its argument (80x80, auto-current then auto-current:crawl_lowrank=96; the known class of
# jax-ml/jax#25861); run inline, it finishes. Walls are comparable only within this setting.
jax.config.update("jax_cpu_enable_async_dispatch", False)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402
from jaxcrack.checkpoints import list_checkpoints, read_checkpoint  # noqa: E402
from jaxcrack.flip_rule import interface_masks, most_unstable  # noqa: E402
from jaxcrack.mechanics import mechanical_energy  # noqa: E402
from jaxcrack.rundir import lattice_from, params_from, read_manifest  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_late import COUNTS, counting, relax_options  # noqa: E402  (the harness's)


def checkpoint_at(run: Path, n_events: int | None) -> dict:
    """The checkpoint after exactly ``n_events`` events (``None``: the newest)."""
    found = dict(list_checkpoints(run))
    if not found:
        raise SystemExit(f"{run}: no checkpoint")
    n = max(found) if n_events is None else n_events
    if n not in found:
        raise SystemExit(f"{run}: no checkpoint after {n} events (there are {sorted(found)})")
    return read_checkpoint(found[n], read_manifest(run))


def flips_from_events(path: Path) -> dict:
    """The flips of a run's ``events.csv`` in the checkpoint's field names."""
    ev = np.genfromtxt(path, delimiter=",", names=True)
    return dict(
        event_cell=ev["cell"].astype(int),
        event_dry=ev["dry"],
        event_p_index=ev["p_index"].astype(int),
    )


def _compare(lat, prm, gamma, phi, p, u, u_ref) -> dict:
    wet_if, _ = interface_masks(lat, jnp.asarray(phi))
    wet_if = np.asarray(wet_if)
    s, s_ref = (np.asarray(jc.margins(lat, v, p, gamma)) for v in (u, u_ref))
    J = [float(mechanical_energy(lat, v, jnp.asarray(phi), p, prm)) for v in (u, u_ref)]
    nxt = [int(most_unstable(lat, v, jnp.asarray(phi), p, gamma)[1]) for v in (u, u_ref)]
    return dict(
        wet_margin_diff=float(np.max(np.abs(s - s_ref)[wet_if])),
        energy_diff=J[0] - J[1],
        same_next_candidate=nxt[0] == nxt[1],
    )


def save_state(path: Path, run_id: str, spec: str, u, phi, p_index: int, n_events: int) -> None:
    """The replayed state after ``n_events`` flips, for ``--resume-state`` (atomic: a replay
    stopped while writing keeps the previous one)."""
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(
        tmp,
        u=np.asarray(u),
        phi=np.asarray(phi),
        p_index=np.asarray(p_index, dtype=np.int64),
        n_events=np.asarray(n_events, dtype=np.int64),
        spec=np.asarray(spec),
        run_id=np.asarray(run_id),
    )
    tmp.replace(path)


def load_state(path: Path, run_id: str, spec: str) -> dict:
    """A state written by :func:`save_state`, as the start of a replay of the same run with the
    same spec."""
    z = dict(np.load(path))
    if str(z["run_id"]) != run_id:
        raise SystemExit(f"{path}: a state of run {str(z['run_id'])!r}, not {run_id!r}")
    if str(z["spec"]) != spec:
        raise SystemExit(f"{path}: written by spec {str(z['spec'])!r}, not {spec!r}")
    return z


def replay(
    run: Path, spec: str, start: dict, flips: dict, stop: int, ref=None, settle=False, save=None
) -> dict:
    m = read_manifest(run)
    lat, prm = lattice_from(m), params_from(m)
    gamma = jnp.asarray(np.load(run / "gamma.npy"))
    ro = relax_options(spec)
    u, phi, k = jnp.asarray(start["u"]), np.array(start["phi"]), int(start["p_index"])
    settled = None
    if settle:
        # The checkpoint's state relaxed once more with this spec, at its own phi and p: where
        # the run's last relaxation ended unconverged, the next flips are then judged in the
        # state it was heading for.
        t = time.perf_counter()
        u, info = jc.relax(lat, u, jnp.asarray(phi), k * prm.dp, prm, options=ro)
        settled = dict(
            wall_s=time.perf_counter() - t,
            iterations=int(info.iterations),
            grad_evals=int(info.grad_evals),
            grad_norm=float(info.grad_norm),
            converged=bool(info.converged),
        )
        print(f"{spec} settle {json.dumps(settled)}", file=sys.stderr, flush=True)
    rows, states = [], []
    for e in range(int(start["n_events"]), stop):
        COUNTS["factorisations"] = 0
        t = time.perf_counter()
        evals, ok, stable_below = 0, True, True
        k_event = int(flips["event_p_index"][e])
        for kk in range(k + 1, k_event + 1):
            # The run stepped past the grid pressure k: nothing was unstable there.
            stable_below &= not bool(most_unstable(lat, u, jnp.asarray(phi), k * prm.dp, gamma)[0])
            u = u * (kk / k) ** (1 / prm.nu)
            u, info = jc.relax(lat, u, jnp.asarray(phi), kk * prm.dp, prm, options=ro)
            evals, ok, k = evals + int(info.grad_evals), ok and bool(info.converged), kk
        # The run chose this event's flip in the state relaxed here (before the flip).
        cell = int(flips["event_cell"][e])
        any_u, cand, cand_margin = most_unstable(lat, u, jnp.asarray(phi), k * prm.dp, gamma)
        run_flip_margin = float(jc.margins(lat, u, k * prm.dp, gamma)[cell])
        phi[cell] = float(flips["event_dry"][e])
        u, info = jc.relax(lat, u, jnp.asarray(phi), k * prm.dp, prm, options=ro)
        jax.block_until_ready(u)
        jax.effects_barrier()
        row = dict(
            event=e,
            wall_s=time.perf_counter() - t,
            iterations=int(info.iterations),
            grad_evals=int(info.grad_evals),
            p_step_grad_evals=evals,
            factorisations=COUNTS["factorisations"],
            grad_norm=float(info.grad_norm),
            converged=bool(info.converged) and ok,
            # The flip relaxed here, judged in the state this spec relaxed before it (the
            # previous row's): is it this state's flip candidate, and at what margins?
            run_flip_is_candidate=bool(any_u) and int(cand) == cell and stable_below,
            candidate_margin=float(cand_margin),
            run_flip_margin=run_flip_margin,
        )
        if ref is not None:
            row.update(_compare(lat, prm, gamma, phi, k * prm.dp, u, ref[len(rows)]))
        rows.append(row)
        states.append(u)
        if save is not None:
            save_state(save, m["run_id"], spec, u, phi, k, e + 1)
        # One line per event on stderr: a long replay stopped early keeps what it measured.
        print(f"{spec} {json.dumps(row)}", file=sys.stderr, flush=True)
    wall = np.array([r["wall_s"] for r in rows])
    ge = np.array([r["grad_evals"] + r["p_step_grad_evals"] for r in rows])
    return dict(
        events=len(rows),
        first_wall_s=float(wall[0]),
        wall_after_first_s=float(wall[1:].sum()),
        grad_evals=int(ge.sum()),
        median_grad_evals=float(np.median(ge)),
        factorisations=int(sum(r["factorisations"] for r in rows[1:])),
        nonconverged=[(r["event"], r["grad_norm"]) for r in rows if not r["converged"]],
        flips_not_candidate=[r["event"] for r in rows if not r["run_flip_is_candidate"]],
        settled_start=settled,
        rows=rows,
    ), states


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="run directory (jaxcrack run) with checkpoints")
    ap.add_argument("--start", type=int, default=None, help="checkpoint to start from (events)")
    ap.add_argument("--stop", type=int, required=True, help="replay events up to this one")
    ap.add_argument(
        "--flips",
        type=Path,
        default=None,
        help="run dir whose newest checkpoint holds the flips (default: RUN)",
    )
    ap.add_argument(
        "--events", type=Path, default=None, help="take the flips from this events.csv instead"
    )
    ap.add_argument("--solvers", nargs="+", default=["auto-current"])
    ap.add_argument(
        "--settle-start",
        action="store_true",
        help="relax the start checkpoint's state once more with each spec before the replay "
        "(a checkpoint after an unconverged relaxation: judge the next flips in the state it "
        "was heading for; use a spec with a larger maxiter)",
    )
    ap.add_argument(
        "--save-state",
        type=Path,
        default=None,
        help="after every event, write the replayed state here (one spec only), so that a "
        "long replay stopped early goes on with --resume-state",
    )
    ap.add_argument(
        "--resume-state",
        type=Path,
        default=None,
        help="start from a state written by --save-state (with the same spec) instead of a "
        "checkpoint",
    )
    ap.add_argument("--out", type=Path, default=Path("replay.json"))
    args = ap.parse_args(argv)
    for s in args.solvers:
        relax_options(s)  # a bad spec fails before any run
    if (args.save_state or args.resume_state) and len(args.solvers) != 1:
        raise SystemExit("--save-state / --resume-state: give one spec in --solvers")
    if args.resume_state and (args.start is not None or args.settle_start):
        raise SystemExit("--resume-state starts from its own state: no --start, --settle-start")
    if args.resume_state:
        start = load_state(args.resume_state, read_manifest(args.run)["run_id"], args.solvers[0])
    else:
        start = checkpoint_at(args.run, args.start)
    if args.events is not None:
        flips = flips_from_events(args.events)
    else:
        flips = checkpoint_at(args.flips or args.run, None)
    n_flips = len(flips["event_cell"])
    if not int(start["n_events"]) < args.stop <= n_flips:
        raise SystemExit(f"--stop must lie in ({int(start['n_events'])}, {n_flips}]")
    out = dict(run=str(args.run), start=int(start["n_events"]), stop=args.stop, runs={})
    counting()  # on for the whole process
    ref = None
    for s in args.solvers:
        out["runs"][s], states = replay(
            args.run,
            s,
            start,
            flips,
            args.stop,
            ref,
            settle=args.settle_start,
            save=args.save_state,
        )
        ref = states if ref is None else ref
        short = {k: v for k, v in out["runs"][s].items() if k != "rows"}
        print(f"{s}: {json.dumps(short)}", flush=True)
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
