"""Batched lanes without lockstep: one flat loop in which each lane runs its own phase.

Vmapped :func:`~jaxcrack.step.advance` runs every nested ``while_loop`` (the passes of the
pressure search, the solver's iterations) until its slowest lane is done, so the other lanes
idle (docs/benchmarks.md, "Vmapped lanes against serial runs": 40-60 % of the lane-work).
Here one call is one ``while_loop`` of *trips* over a batch of ``B`` lanes. In a trip

1. every lane in the middle of a relaxation makes one gradient evaluation of its solver's
   L-BFGS first stage (:func:`jaxcrack.solvers.first_stage`): a lane whose last iteration has
   ended starts the next (its direction), each evaluates its line search once, and a lane
   whose search has ended takes the step (vmapped over the lanes, masked for the others);
2. every lane whose relaxation has ended, or that is at an event boundary, makes its
   transition on its own (a loop over those lanes, nothing vmapped): it finishes the
   relaxation (running the solver's later stages where the first did not converge), books
   the pass (:func:`~jaxcrack.step.end_pass`), and starts the next pass's relaxation or
   finishes the event (:func:`~jaxcrack.step.finish_event`).

The call returns after the first trip in which some lane finished an event (or when every lane
is done); the other lanes keep their solver state in :class:`MachineState` and go on from it
in the next call. So each call gives each lane at most one event, as vmapped ``advance`` does,
and :class:`~jaxcrack.invasion.Runner` drives both the same way. No lane waits for another's
relaxation, pressure search or line search; the lanes that are done (a batch's tail) still
take their share of every vmapped evaluation. Measured in docs/benchmarks.md ("Lanes as a
per-lane state machine"): on a CPU a trip of ``B`` lanes costs as much as ``B`` single-lane
evaluations, so the machine pays where the lanes of a trip run in parallel (a GPU).
``transitions="lanes"`` evaluates only the lanes that need it, one after another (the
CPU's way; measured there too, and still below serial runs on one core).

The passes are those of :func:`~jaxcrack.step.advance`, built from the same functions, and the
first stage is :func:`~jaxcrack.lbfgs.lbfgs_minimize`'s own iteration, so each lane makes the
flips its single-lane run makes (equal to rounding: vmapped arithmetic need not round as the
single-lane program does). A solver without an L-BFGS first stage (``newton``,
``auto-current``, the library solvers) runs each event of a lane whole in its transition: the
lanes then take turns inside one compiled program.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import precond
from .contract import RelaxInfo, no_relaxation
from .lbfgs import (
    LBFGSState,
    lbfgs_accept,
    lbfgs_direction,
    lbfgs_info,
    lbfgs_init,
    lbfgs_running,
    not_descent,
)
from .linesearch import (
    LineSearchState,
    wolfe_evaluate,
    wolfe_init,
    wolfe_result,
    wolfe_running,
)
from .mechanics import free_to_full, full_to_free
from .options import RelaxOptions
from .params import Params
from .relaxation import problem
from .solvers import descent_value_and_grad, fallback, first_stage, preconditioner_factor
from .step import (
    P_SEARCH_GROWTH,
    InvasionState,
    PassCarry,
    StepRecord,
    Stops,
    advance,
    begin_passes,
    end_pass,
    finish_event,
    pass_problem,
    passes_go_on,
)

__all__ = [
    "TRANSITIONS",
    "default_transitions",
    "Relaxation",
    "MachineStats",
    "MachineState",
    "start",
    "machine_step",
    "compiled_machine",
    "compiled_refill",
    "LaneSlots",
]


# How a trip makes the transitions of the lanes that need one, and (``"lanes"``) its
# first-stage evaluations (see machine_step).
TRANSITIONS = ("loop", "vmap", "lanes")


class Relaxation(NamedTuple):
    """One lane's relaxation in progress: the first stage's iterate ``it``, its preconditioner
    ``factor`` (a :class:`~jaxcrack.precond.BlockFactor`, or ``()`` for plain L-BFGS), the
    relaxed ``phi`` ``(M,)``, the pressure ``p`` and the grid index ``j`` its pass tries; the
    iteration in progress: its direction ``d`` ``(n,)``, ``dphi0 = g . d``, whether it is a
    fresh (steepest-descent) one, its line search ``ls`` and whether that is under way
    (``searching``)."""

    it: LBFGSState
    factor: Any
    phi: jax.Array
    p: jax.Array
    j: jax.Array
    d: jax.Array
    dphi0: jax.Array
    fresh: jax.Array
    ls: LineSearchState
    searching: jax.Array


class MachineStats(NamedTuple):
    """Counters since :func:`start` (int64 scalars). trips: trips of the loop; live: the
    lanes not yet done, summed over trips; iterating: first-stage iterations completed;
    evals: lane-evaluations of their line searches (at most one per lane and trip);
    lockstep_evals: ``B`` per trip that evaluated (what the vmapped evaluations cost);
    transitions: lane transitions. ``evals / (B trips)`` is the lane utilisation,
    ``evals / live`` the same without the lanes that have finished their runs (the tail of a
    batch)."""

    trips: jax.Array
    live: jax.Array
    iterating: jax.Array
    evals: jax.Array
    lockstep_evals: jax.Array
    transitions: jax.Array


class MachineState(NamedTuple):
    """The lanes between two calls (each leaf has the lane axis ``B`` first, but ``stats``).

    event: each lane at its last event boundary (what results and snapshots read); carry,
    has_wet: its event in progress; relax: its relaxation in progress; relaxing: whether one
    is (else the lane is at ``event`` and its next trip starts an event); record: the
    :class:`~jaxcrack.step.StepRecord` of its last finished event.
    """

    event: InvasionState
    carry: PassCarry
    has_wet: jax.Array
    relax: Relaxation
    relaxing: jax.Array
    record: StepRecord
    stats: MachineStats


def _select(mask, new, old):
    """``new`` in the lanes of ``mask`` ``(B,)``, ``old`` elsewhere (pytrees, lane axis first)."""
    return jax.tree.map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old
    )


def _lane(tree, b):
    return jax.tree.map(lambda a: a[b], tree)


def _set_lane(tree, b, lane):
    return jax.tree.map(lambda a, x: a.at[b].set(x), tree, lane)


def _machine_fns(lattice, options: RelaxOptions, p_search: str):
    """The per-lane pieces of a trip for this lattice and options."""
    stage = first_stage(options)
    growth = P_SEARCH_GROWTH[p_search]
    gtol = options.gtol

    def hinv_of(factor):
        if stage is None or stage.preconditioner is None:
            return None
        return lambda q: precond.apply_inverse(lattice, factor, q)

    def init_relax(u0, phi, p, j, params):
        x0 = full_to_free(lattice, u0)
        pb = problem(lattice, phi, p, params)
        factor = ()
        if stage is not None and stage.preconditioner is not None:
            strip = x0 if stage.preconditioner == "strip" else None
            factor = preconditioner_factor(lattice, p, params, strip)
        it = lbfgs_init(pb.grad_fn, x0, value_and_grad_fn=descent_value_and_grad(pb, options))
        zero = jnp.zeros((), x0.dtype)
        ls = wolfe_init(x0, zero, jnp.ones((), x0.dtype), it.f)
        no = jnp.array(False)
        return Relaxation(it, factor, pb.phi, p, j, jnp.zeros_like(x0), zero, no, ls, no)

    def running(r: Relaxation):
        return lbfgs_running(r.it, gtol, stage.maxiter)

    def start_iterations(relax: Relaxation, go):
        """The lanes ``go`` of the batch start an iteration of
        :func:`~jaxcrack.lbfgs.lbfgs_minimize`: its direction, with the fall-back to steepest
        descent decided once for the batch (vmapped, ``lax.cond`` would pay the extra
        preconditioner solve on every lane, every iteration), and its line search."""

        def direction(r):
            return lbfgs_direction(r.it, hinv=hinv_of(r.factor), fallback=False)

        d, fresh = jax.vmap(direction)(relax)
        if stage.preconditioner is not None:
            bad = go & jax.vmap(not_descent)(relax.it.g, d)

            def steepest(d):
                sd = jax.vmap(lambda r: -hinv_of(r.factor)(r.it.g))(relax)
                return jnp.where(bad[:, None], sd, d)

            d = lax.cond(jnp.any(bad), steepest, lambda d: d, d)
        dphi0 = jax.vmap(jnp.vdot)(relax.it.g, d)
        one = jnp.ones((), d.dtype)
        ls = jax.vmap(lambda x, dphi0, f: wolfe_init(x, dphi0, one, f))(
            relax.it.x, dphi0, relax.it.f
        )
        # Only the fields of the iteration change (a select over the whole relaxation would
        # copy every lane's history each trip).
        old = (relax.d, relax.dphi0, relax.fresh, relax.ls, relax.searching)
        d, dphi0, fresh, ls, searching = _select(go, (d, dphi0, fresh, ls, go), old)
        return relax._replace(d=d, dphi0=dphi0, fresh=fresh, ls=ls, searching=searching)

    def line_search_eval(r: Relaxation, params) -> LineSearchState:
        """One lane's line search after one more evaluation."""
        pb = problem(lattice, r.phi, r.p, params)
        vg = descent_value_and_grad(pb, options)
        return wolfe_evaluate(
            r.ls, vg, pb.grad_fn, r.it.x, r.d, r.dphi0, r.it.f, ftol=options.armijo_ftol
        )

    def evaluate(relax: Relaxation, go, params):
        """One line-search evaluation of each lane ``go`` (the only gradient evaluation a lane
        makes in a trip, so that no lane waits for another's longer search)."""
        ls = jax.vmap(line_search_eval, in_axes=(0, None))(relax, params)
        return relax._replace(ls=_select(go, ls, relax.ls))

    def accept(relax: Relaxation, go):
        """The lanes ``go``, whose line search has ended, take its step and store the pair."""

        def one(r, active):
            return lbfgs_accept(r.it, r.d, r.fresh, wolfe_result(r.ls), active=active)

        it = jax.vmap(one)(relax, go)
        return relax._replace(it=it, searching=relax.searching & ~go)

    def rest(r: Relaxation, x, info: RelaxInfo, params) -> tuple[jax.Array, RelaxInfo]:
        """The solver's later stages from the first stage's unconverged ``(x, info)``,
        composed as :func:`~jaxcrack.solvers.fallback` composes them."""
        pb = problem(lattice, r.phi, r.p, params)
        return fallback(lambda pb, x, opts, previous: (x, info), stage.rest)(pb, x, options)

    def lane_trip(relax: Relaxation, go, params):
        """The same trip work as ``start_iterations``, ``evaluate`` and ``accept``, one lane
        after another and only in the lanes ``go`` (the lanes in a relaxation that evaluate
        in this trip): returns ``(relax, ended)``. Each lane runs the single-lane arithmetic
        (its steepest-descent fall-back a ``lax.cond`` of its own), so a trip costs what its
        evaluating lanes cost: the choice on a CPU, where a vmapped evaluation of ``B`` lanes
        costs as much as ``B`` single ones whether or not a lane evaluates."""

        def start_one(r):
            d, fresh = lbfgs_direction(r.it, hinv=hinv_of(r.factor))
            dphi0 = jnp.vdot(r.it.g, d)
            ls = wolfe_init(r.it.x, dphi0, jnp.ones((), d.dtype), r.it.f)
            return r._replace(d=d, dphi0=dphi0, fresh=fresh, ls=ls, searching=jnp.array(True))

        def work(r):
            r = lax.cond(r.searching, lambda r: r, start_one, r)
            r = r._replace(ls=line_search_eval(r, params))
            ended = ~wolfe_running(r.ls)

            def take(r):
                it = lbfgs_accept(r.it, r.d, r.fresh, wolfe_result(r.ls))
                return r._replace(it=it, searching=jnp.array(False))

            return lax.cond(ended, take, lambda r: r, r), ended

        # Only the fields a trip changes go back (the factor, phi, p and j stay).
        fields = ("it", "d", "dphi0", "fresh", "ls", "searching")

        # Unrolled over the lanes (static indices): a loop over lanes would carry the whole
        # batch, and XLA copies that carry in and out of every trip's inner loop; each cond
        # takes one lane's fields only.
        ended = []
        for b in range(go.shape[0]):
            r, e = lax.cond(go[b], work, lambda r: (r, jnp.array(False)), _lane(relax, b))
            relax = relax._replace(
                **{f: _set_lane(getattr(relax, f), b, getattr(r, f)) for f in fields}
            )
            ended.append(e)
        return relax, jnp.stack(ended)

    steps = (start_iterations, evaluate, accept, lane_trip)
    return stage, growth, init_relax, running, steps, rest


def _idle_record(event: InvasionState, last: StepRecord) -> StepRecord:
    # A lane that made no event in a call: its last record (progress bars read it), marked as
    # not flipped, finite, with the lane's status.
    return last._replace(
        flipped=jnp.zeros_like(last.flipped),
        finite=jnp.ones_like(last.finite),
        done=event.done,
        reason=event.reason,
    )


def start(lattice, options: RelaxOptions, event: InvasionState, gamma, params: Params,
          p_search: str = "step") -> MachineState:  # fmt: skip
    """The machine state of lanes at the event boundaries ``event`` (batched ``(B, ...)``;
    ``gamma`` ``(B, M)``): every lane starts its next event in the next call."""
    _, _, init_relax, _, _, _ = _machine_fns(lattice, options, p_search)

    def one(ev, g):
        c, has_wet = begin_passes(lattice, ev, g, params)
        relax = init_relax(ev.u, ev.phi, ev.p_index * params.dp, ev.p_index, params)
        stops = Stops(*(jnp.zeros((), d) for d in (jnp.float64, jnp.float64, jnp.int64, jnp.int64)))
        _, rec = finish_event(lattice, ev, c, g, params, stops, has_wet)
        return c, has_wet, relax, rec

    shapes = jax.eval_shape(jax.vmap(one), event, gamma)
    c, has_wet, relax, rec = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    zero = jnp.zeros((), jnp.int64)
    return MachineState(
        event=event,
        carry=c,
        has_wet=has_wet,
        relax=relax,
        relaxing=jnp.zeros(event.done.shape, bool),
        record=_idle_record(event, rec),
        stats=MachineStats(zero, zero, zero, zero, zero, zero),
    )


def machine_step(
    lattice,
    options: RelaxOptions,
    m: MachineState,
    gamma,
    params: Params,
    stops: Stops,
    p_search: str = "step",
    transitions: str = "loop",
):
    """Run the lanes of ``m`` until some lane finishes an event (or all are done): returns
    ``(m, StepRecord)``, the record batched over lanes with ``flipped`` false for the lanes
    that made no event in this call. Pure; ``lattice``, ``options``, ``p_search`` and
    ``transitions`` static.

    ``transitions``: ``"loop"`` makes the lanes' transitions one lane after another, each only
    where it is needed (its cost follows the lanes that need one: the choice on a CPU, where a
    vmapped transition costs as much as ``B`` single ones); ``"vmap"`` makes them for all lanes
    at once and keeps the lanes that needed one (one transition's time where the lanes run in
    parallel: a GPU). ``"lanes"`` makes the transitions as ``"loop"`` and also the first
    stage's part of a trip lane by lane: the program is unrolled over the ``B`` lanes, and
    each lane's evaluation is a ``lax.cond`` of its own, so a trip costs what its evaluating
    lanes cost and a lane that is done costs nothing (for small ``B`` on a CPU: the program,
    and its compile time, grow with ``B``). The later stages of ``auto`` (rare) always run
    lane by lane."""
    if transitions not in TRANSITIONS:
        raise ValueError(f"transitions must be one of {TRANSITIONS}, got {transitions!r}")
    stage, growth, init_relax, running, steps, rest = _machine_fns(lattice, options, p_search)
    start_iterations, evaluate, accept, lane_trip = steps
    trip_loop = transitions == "lanes"
    B = m.relaxing.shape[0]

    def transition(lane, g, x, info):
        ev, c, has_wet, relax, relaxing, rec = lane
        if stage is None:  # the whole event at once, as advance makes it
            new_ev, rec = advance(lattice, options, ev, g, params, stops, p_search)
            return (new_ev, c, has_wet, relax, jnp.array(False), rec), jnp.array(True)

        def after_relax(_):
            u = free_to_full(lattice, x)
            return end_pass(lattice, c, u, info, relax.p, relax.j, g, growth), has_wet

        def begin(_):
            return begin_passes(lattice, ev, g, params)

        c2, wet2 = lax.cond(relaxing, after_relax, begin, None)

        def next_pass(_):
            u0, phi, p, j = pass_problem(c2, params, stops)
            r = init_relax(u0, phi, p, j, params)
            return (ev, c2, wet2, r, jnp.array(True), rec), jnp.array(False)

        def finish(_):
            new_ev, new_rec = finish_event(lattice, ev, c2, g, params, stops, wet2)
            return (new_ev, c2, wet2, relax, jnp.array(False), new_rec), jnp.array(True)

        return lax.cond(passes_go_on(c2, ~ev.done, wet2, stops), next_pass, finish, None)

    def trip(loop):
        m, fresh = loop
        relax, stats = m.relax, m.stats
        # 1. one gradient evaluation of every lane in a relaxation: a lane whose last
        # iteration ended starts the next one (its direction), evaluates its line search once,
        # and takes the step where the search has ended.
        if stage is not None and trip_loop:
            go = m.relaxing & (relax.searching | jax.vmap(running)(relax))
            relax, ended = lane_trip(relax, go, params)
            stats = stats._replace(
                iterating=stats.iterating + jnp.sum(ended),
                evals=stats.evals + jnp.sum(go),
                lockstep_evals=stats.lockstep_evals + jnp.sum(go),
            )
        elif stage is not None:
            skip = lambda r: r  # noqa: E731
            begin = m.relaxing & ~relax.searching & jax.vmap(running)(relax)
            relax = lax.cond(jnp.any(begin), lambda r: start_iterations(r, begin), skip, relax)
            go = m.relaxing & relax.searching
            relax = lax.cond(jnp.any(go), lambda r: evaluate(r, go, params), skip, relax)
            ended = go & ~jax.vmap(wolfe_running)(relax.ls)
            relax = lax.cond(jnp.any(ended), lambda r: accept(r, ended), skip, relax)
            stats = stats._replace(
                iterating=stats.iterating + jnp.sum(ended),
                evals=stats.evals + jnp.sum(go),
                lockstep_evals=stats.lockstep_evals + B * jnp.any(go),
            )
        if stage is not None:
            need = ~m.event.done & m.relaxing & ~relax.searching & ~jax.vmap(running)(relax)
            need = need | (~m.event.done & ~m.relaxing)
        else:
            need = ~m.event.done
        need = need & ~fresh
        # 2. each lane that needs one makes its transition
        lanes = (m.event, m.carry, m.has_wet, relax, m.relaxing, m.record)
        if stage is not None:
            x = relax.it.x
            info = jax.vmap(lambda it: lbfgs_info(it, options.gtol))(relax.it)
        else:  # unused: the transition makes the whole event
            x = jnp.zeros((B, 1))
            info = jax.vmap(lambda _: no_relaxation())(jnp.arange(B))
        if stage is not None and stage.rest is not None:
            more = need & m.relaxing & ~info.converged

            def rest_of(b, xi):
                def run(xi):
                    x, info = xi
                    xb, ib = rest(_lane(relax, b), x[b], _lane(info, b), params)
                    return x.at[b].set(xb), _set_lane(info, b, ib)

                return lax.cond(more[b], run, lambda xi: xi, xi)

            x, info = lax.cond(
                jnp.any(more), lambda xi: lax.fori_loop(0, B, rest_of, xi), lambda xi: xi, (x, info)
            )

        if transitions == "vmap":

            def all_lanes(c):
                lanes, fresh = c
                new, finished = jax.vmap(transition)(lanes, gamma, x, info)
                return _select(need, new, lanes), fresh | (need & finished)

            moved = all_lanes
        else:

            def one(b, c):
                lanes, fresh = c

                def move(c):
                    lanes, fresh = c
                    lane, finished = transition(_lane(lanes, b), gamma[b], x[b], _lane(info, b))
                    return _set_lane(lanes, b, lane), fresh.at[b].set(finished)

                return lax.cond(need[b], move, lambda c: c, (lanes, fresh))

            def moved(c):
                return lax.fori_loop(0, B, one, c)

        lanes, fresh = lax.cond(jnp.any(need), moved, lambda c: c, (lanes, fresh))
        ev, carry, has_wet, relax, relaxing, record = lanes
        stats = stats._replace(
            trips=stats.trips + 1,
            live=stats.live + jnp.sum(~m.event.done),
            transitions=stats.transitions + jnp.sum(need),
        )
        return m._replace(
            event=ev,
            carry=carry,
            has_wet=has_wet,
            relax=relax,
            relaxing=relaxing,
            record=record,
            stats=stats,
        ), fresh

    def more(loop):
        m, fresh = loop
        return ~jnp.any(fresh) & jnp.any(~m.event.done)

    m, fresh = lax.while_loop(more, trip, (m, jnp.zeros((B,), bool)))
    idle = _idle_record(m.event, m.record)
    out = jax.tree.map(lambda a, b: jnp.where(fresh, a, b), m.record, idle)
    return m, out


def default_transitions() -> str:
    """``"loop"`` on a CPU, ``"vmap"`` on an accelerator (see :func:`machine_step`)."""
    return "loop" if jax.default_backend() == "cpu" else "vmap"


@functools.cache
def compiled_machine(lattice, options: RelaxOptions, p_search: str = "step", transitions=None):
    """``(start, step)`` jitted for one lattice, options, ``p_search`` and ``transitions``
    (default :func:`default_transitions`; cached): ``start(event, gamma, params) ->
    MachineState`` and ``step(m, gamma, params, stops) -> (m, StepRecord)``
    (:func:`machine_step`)."""
    transitions = transitions or default_transitions()
    start_fn = jax.jit(functools.partial(start, lattice, options, p_search=p_search))
    step_fn = jax.jit(
        functools.partial(
            machine_step, lattice, options, p_search=p_search, transitions=transitions
        )
    )
    return start_fn, step_fn


@functools.cache
def compiled_refill(lattice, options: RelaxOptions, p_search: str = "step"):
    """``(m, slot, event, gamma, params) -> m`` jitted (cached): lane ``slot`` of ``m`` starts
    afresh at the event boundary ``event`` (one lane, no lane axis) with ``gamma`` ``(M,)``."""

    def refill(m, slot, event, gamma, params):
        one = start(
            lattice, options, jax.tree.map(lambda a: a[None], event), gamma[None], params, p_search
        )
        lanes = jax.tree.map(
            lambda a, r: a.at[slot].set(r[0]), m._replace(stats=()), one._replace(stats=())
        )
        return lanes._replace(stats=m.stats)

    return jax.jit(refill)


class LaneSlots:
    """Host-side bookkeeping of a machine with fewer lanes (*slots*) than runs: each slot runs
    one run at a time, and a slot whose run has ended takes the next run that has not started,
    so that a large ensemble keeps every slot busy until its last runs (not built into the
    compiled program: a slot is refilled between two calls).

    ``pending``: the start states of all ``B`` runs (lane axis first); ``gamma`` ``(B, M)``;
    ``k``: the slots. Run ``slot_run[s]`` is in slot ``s``.
    """

    def __init__(self, lattice, options, p_search, pending: InvasionState, gamma, k: int):
        self.B, self.k = int(gamma.shape[0]), int(k)
        self.pending = jax.device_get(pending)
        self.gamma = gamma
        self.slot_run = list(range(self.k))
        self.next_run = self.k
        self.final: dict[int, InvasionState] = {}
        self._refill = compiled_refill(lattice, options, p_search)

    def first(self):
        """The start states and gammas of the first ``k`` runs (lane axis first)."""
        rows = jax.tree.map(lambda a: jnp.asarray(a[: self.k]), self.pending)
        return rows, self.gamma[: self.k]

    def run_record(self, rec: StepRecord, done) -> StepRecord:
        """A call's record per slot as a record per run (NumPy): runs not in a slot made no
        flip, are finite, and keep their ``done``."""
        out = {}
        idx = np.asarray(self.slot_run)
        for name, a in rec._asdict().items():
            a = np.asarray(a)
            full = np.repeat(a[:1], self.B)
            full[idx] = a
            out[name] = full
        others = np.setdiff1d(np.arange(self.B), idx)
        out["flipped"][others] = False
        out["finite"][others] = True
        out["done"][others] = np.asarray(done)[others]
        return StepRecord(**out)

    def event_states(self, event: InvasionState) -> InvasionState:
        """Every run's state at its last event boundary (NumPy, lane axis first): from its slot,
        from where it ended, or its start."""
        ev = jax.device_get(event)
        rows = []
        for b in range(self.B):
            if b in self.slot_run:
                s = self.slot_run.index(b)
                rows.append(jax.tree.map(lambda a, s=s: a[s], ev))
            elif b in self.final:
                rows.append(self.final[b])
            else:
                rows.append(jax.tree.map(lambda a, b=b: a[b], self.pending))
        return jax.tree.map(lambda *xs: np.stack(xs), *rows)

    def refill(self, m: MachineState, gamma_in, ended, params):
        """Give each slot whose run has ended (``ended[b]`` per run) the next run: returns
        ``(m, gamma_in)``."""
        ev = None
        for s, b in enumerate(self.slot_run):
            if not ended[b] or self.next_run >= self.B:
                continue
            if ev is None:
                ev = jax.device_get(m.event)
            self.final[b] = jax.tree.map(lambda a, s=s: a[s], ev)
            nb = self.next_run
            self.next_run += 1
            start_b = jax.tree.map(lambda a, nb=nb: jnp.asarray(a[nb]), self.pending)
            m = self._refill(m, s, start_b, self.gamma[nb], params)
            gamma_in = gamma_in.at[s].set(self.gamma[nb])
            self.slot_run[s] = nb
        return m, gamma_in
