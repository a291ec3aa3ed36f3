"""The host-side driver: :class:`Runner`, :func:`simulate` and :func:`simulate_batch`.

:class:`Runner` validates the inputs (before anything is compiled), calls the jitted event step
(:mod:`jaxcrack.step`) once per event and keeps the event table. Between two calls the run sits
at an event boundary, where a caller may stop, write the new events, or save a
:class:`~jaxcrack.results.ResumePoint` and continue later bit for bit (:mod:`jaxcrack.runloop`
builds crash-safe run directories on it). :func:`simulate_batch` vmaps the same step over lanes,
which run in lockstep; each lane stops on its own condition and then idles. With several local
devices the lanes are split over them (``jax.shard_map`` over a mesh axis ``"seeds"``). With
``lanes="threads"`` it runs one single-lane :class:`Runner` per lane on host threads instead,
so that on a CPU no lane waits for another.
"""

from __future__ import annotations

import sys
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import analytic
from ._checks import is_concrete, require_x64
from .disorder import check_gamma, warn_gamma_range
from .initial import check_initial_phi, start_index
from .lanes import cpu_cores, run_to_end
from .lattice import TriangularLattice, check_run_memory
from .machine import TRANSITIONS, LaneSlots, compiled_machine
from .options import RUN_ARGS_DOC, RelaxOptions, RunOptions, relax_options_of, run_options_of
from .params import Params
from .results import ResumePoint, SimulationResult, Snapshot, make_result, versions
from .schema import COLUMNS, STOP_REASONS
from .step import (
    InvasionState,
    StepRecord,
    Stops,
    compiled_advance,
    compiled_relax,
    compiled_start_check,
    initial_state,
    seed_shards,
)

__all__ = [
    "NonConvergenceError",
    "NewEvent",
    "Runner",
    "DEFAULT_P_MAX_DGAMMAS",
    "simulate",
    "simulate_batch",
    "LANE_MODES",
    "progress_fields",
    "validate_model",
]

# Default p_max = p_onset + this many dgamma: past it even a rigid lattice has dried every
# reachable cell.
DEFAULT_P_MAX_DGAMMAS = 20.0
# How simulate_batch runs its lanes: one vmapped step, single-lane steps on host threads, or
# the per-lane state machine of jaxcrack.machine.
LANE_MODES = ("vmap", "threads", "machine")
# The keyword defaults of simulate and simulate_batch are RunOptions' own.
_DEFAULTS = RunOptions()


class NonConvergenceError(RuntimeError):
    """A relaxation did not reach ``gtol`` and the run was told to raise."""


class NewEvent(NamedTuple):
    """One flip reported by :meth:`Runner.step`: lane, event index (0-based), the lane's
    :class:`~jaxcrack.step.StepRecord` (NumPy scalars) and the :class:`Snapshot` taken after
    it, if any."""

    lane: int
    index: int
    record: StepRecord
    snapshot: Snapshot | None


def _lane(tree, b):
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[b], tree)


def validate_model(lattice, params) -> None:
    """The lattice and concrete scalar :class:`Params` of a run (``ValueError`` naming them)."""
    if not isinstance(lattice, TriangularLattice):
        raise ValueError(f"lattice must be a TriangularLattice, got {type(lattice).__name__}")
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxcrack.Params, got {type(params).__name__}")
    if not is_concrete(params):
        raise ValueError("simulate needs concrete Params (K, G, dgamma, dp not traced)")
    for name in ("K", "G", "dgamma", "dp"):
        if np.ndim(getattr(params, name)) != 0:
            raise ValueError(
                f"params.{name} must be a scalar for simulate, got shape "
                f"{np.shape(getattr(params, name))}"
            )


class Runner:
    """The step-by-step driver behind :func:`simulate` and :func:`simulate_batch`.

    Build it with the same arguments as :func:`simulate` (the run options as keywords or as
    one :class:`~jaxcrack.options.RunOptions`, ``options=``; all inputs are validated here,
    before anything is compiled), then call :meth:`step` until :attr:`finished`; each call
    advances every running lane to its next flip (one jitted call) and returns the flips as
    :class:`NewEvent`. Between two calls the run is at an event boundary: a caller may stop
    there (a stop flag), write the events, or save :meth:`resume_point` and later continue the
    run exactly with ``Runner(..., resume=point)``. ``relax_options`` sets the tunables of the
    relaxation (:class:`~jaxcrack.options.RelaxOptions`; its solver, gtol and maxiter must be the
    run's). ``machine=True`` (with ``batched=True``) steps the lanes with the per-lane state
    machine of :mod:`jaxcrack.machine` instead of vmapped :func:`~jaxcrack.step.advance`; a
    call still gives each lane at most one flip (``"loop"``, ``"vmap"`` or ``"lanes"`` name how
    its transitions run, :func:`~jaxcrack.machine.machine_step`; ``True`` takes
    :func:`~jaxcrack.machine.default_transitions`).
    :meth:`results` gives the :class:`~jaxcrack.results.SimulationResult` list at any boundary.

    Resuming is bitwise exact on one machine: the continued run executes the same compiled step
    on the same float64 inputs as the uninterrupted one.
    """

    def __init__(
        self,
        lattice,
        gamma,
        params,
        *,
        options: RunOptions | None = None,
        batched=False,
        resume: ResumePoint | None = None,
        shard: bool | None = None,
        initial_phi=None,
        p_start=None,
        relax_options: RelaxOptions | None = None,
        machine: bool | str = False,
        slots: int | None = None,
        **run_kwargs,
    ):
        require_x64()
        if machine not in (False, True, *TRANSITIONS):
            raise ValueError(f"machine must be a bool or one of {TRANSITIONS}, got {machine!r}")
        if machine and not batched:
            raise ValueError("machine=True runs batched lanes: pass batched=True")
        bad = isinstance(slots, bool) or not isinstance(slots, (int, np.integer)) or slots < 1
        if slots is not None and (not machine or bad):
            raise ValueError(f"slots needs machine=True and an integer >= 1, got {slots!r}")
        if machine and shard:
            raise ValueError("machine=True runs on one device: shard=True is for vmapped lanes")
        opts = run_options_of(options, run_kwargs)
        relax_options = relax_options_of(opts, relax_options)
        if isinstance(lattice, TriangularLattice):
            gamma = check_gamma(gamma, lattice, batched=batched)
            initial_phi = check_initial_phi(
                initial_phi, lattice, opts.start, opts.p_max, resume, p_start
            )
        gamma_b = np.asarray(gamma) if batched else np.asarray(gamma)[None]
        validate_model(lattice, params)
        check_run_memory(lattice.nx, lattice.ny)
        if resume is not None and batched:
            raise ValueError("resume is supported for single-lane runs only (batched=False)")
        self.lattice = lattice
        self.params = params
        self.options = opts
        self.gamma_b = gamma_b
        self.batched = bool(batched)
        self.B = gamma_b.shape[0]
        self.machine = bool(machine)
        self.n_shards = seed_shards(self.B, shard) if self.batched and not machine else 1
        # Idle copies of the last lane fill the final device's block (they start done).
        self._n_lanes = -(-self.B // self.n_shards) * self.n_shards
        self.relax_options = relax_options
        self.snapshot_every = opts.snapshot_every
        self.on_nonconvergence = opts.on_nonconvergence
        self.initial_phi = initial_phi
        if initial_phi is None:
            self.onset_index = start_index(lattice, gamma_b, params, opts.start)
        else:
            # A dry region can grow at pressures far below the pristine onset, and even where
            # the hardness condition forbids the first invasion (paper, Sec. V C).
            self.onset_index = int(np.floor(float(p_start or 0.0) / float(params.dp) + 1e-9))
        self.dp = dp = float(params.dp)
        p_max = opts.p_max
        if p_max is None:
            p_onset = analytic.surface_onset_pressure(
                lattice, gamma_b, params.K, params.G, params.nu
            )
            p_max = p_onset + DEFAULT_P_MAX_DGAMMAS * float(params.dgamma)
        self.p_max = float(p_max)
        self.p_max_index = int(np.floor(p_max / dp + 1e-9))
        if self.p_max_index < self.onset_index:
            raise ValueError(
                f"p_max = {p_max:g} lies below the onset of invasion "
                f"(p = {self.onset_index * dp:g}); nothing would happen"
            )
        stop_depth, stop_dry, max_events = opts.stop_depth, opts.stop_dry_fraction, opts.max_events
        self.stops = Stops(
            stop_depth=jnp.asarray(np.inf if stop_depth is None else float(stop_depth)),
            stop_dry_fraction=jnp.asarray(np.inf if stop_dry is None else float(stop_dry)),
            p_max_index=jnp.asarray(self.p_max_index, dtype=jnp.int64),
            max_events=jnp.asarray(
                np.iinfo(np.int64).max if max_events is None else int(max_events), dtype=jnp.int64
            ),
        )
        pad = self._n_lanes - self.B
        gamma_j = jnp.asarray(np.concatenate([gamma_b, np.repeat(gamma_b[-1:], pad, axis=0)]))
        self._gamma_in = gamma_j if self.batched else gamma_j[0]
        if self.machine:
            transitions = machine if isinstance(machine, str) else None
            machine_start, self._step = compiled_machine(
                lattice, self.relax_options, opts.p_search, transitions
            )
        else:
            self._step = compiled_advance(
                lattice, self.relax_options, self.batched, self.n_shards, opts.p_search
            )
        self.columns = [{name: [] for name, _ in COLUMNS} for _ in range(self.B)]
        self.snapshots = [[] for _ in range(self.B)]
        self.stop_override = [None] * self.B
        self.last_record = None
        self.warn_stacklevel = 2  # non-convergence warnings point at the caller of step()
        # Added to lane numbers in messages, so that the runner of one threaded lane names it.
        self.lane_offset = 0
        if resume is None:
            n0 = self.onset_index
            states = [
                initial_state(lattice, gamma_j[b], params, n0, start=opts.start, phi=initial_phi)
                for b in range(self._n_lanes)
            ]
            state = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
            state = state._replace(done=jnp.arange(self._n_lanes) >= self.B)
            state = state._replace(u=self._polish_start(state, n0 * dp))
            if not self.batched:
                state = jax.tree_util.tree_map(lambda x: x[0], state)
            if self.machine:
                k = self.B if slots is None else min(int(slots), self.B)
                self._slots = LaneSlots(
                    lattice, self.relax_options, opts.p_search, state, self._gamma_in, k
                )
                state, self._gamma_in = self._slots.first()
                state = machine_start(state, self._gamma_in, params)
            self.state = state
        else:
            self._load(resume)
        self._done = np.atleast_1d(np.asarray(jax.device_get(self._event_state.done))).copy()

    def _polish_start(self, state, p):
        """Relax the start state. The analytic uniaxial state is exact (max|grad| ~ 1e-14) when
        ``b |U_a| > 1``, and so is the undeformed lattice at ``p = 0``: such a start is kept as
        it is, and its relaxation is not even compiled. For the solvers of
        :data:`~jaxcrack.solvers.KEEPS_CONVERGED_START` this is bitwise what relaxing it gives;
        jaxopt's loops would still take steps within the tolerance."""
        lattice, opts = self.lattice, self.relax_options
        if self.n_shards == 1:
            gn, u = compiled_start_check(lattice)(state.u, state.phi, p, self.params)
            if float(gn) <= opts.gtol:
                return u
        relax_fn = compiled_relax(lattice, opts, True, self.n_shards)
        u0, _ = relax_fn(state.u, state.phi, p, self.params)
        return u0

    def _load(self, point: ResumePoint):
        if int(point.onset_index) != self.onset_index:
            raise ValueError(
                f"resume point starts at grid index {int(point.onset_index)} but these "
                f"parameters and gamma start at {self.onset_index}: not the same run"
            )
        st = point.state
        n = int(st.n_events)
        u = np.asarray(st.u, dtype=np.float64)
        phi = np.asarray(st.phi, dtype=np.float64)
        if u.shape != (self.lattice.num_vertices, 2) or phi.shape != (self.lattice.num_cells,):
            raise ValueError(
                f"resume state has u {u.shape}, phi {phi.shape}; this lattice needs "
                f"u ({self.lattice.num_vertices}, 2), phi ({self.lattice.num_cells},)"
            )
        for name, dtype in COLUMNS:
            col = np.asarray(point.columns[name], dtype=dtype)
            if col.shape != (n,):
                raise ValueError(f"resume column {name!r} has shape {col.shape}, expected ({n},)")
            self.columns[0][name] = list(col)
        # Same constructors (dtypes, weak types) as initial_state, so nothing retraces.
        self.state = InvasionState(
            u=jnp.asarray(u),
            phi=jnp.asarray(phi),
            p_index=jnp.asarray(int(st.p_index), dtype=jnp.int64),
            n_events=jnp.array(n, dtype=jnp.int64),
            done=jnp.array(bool(st.done)),
            reason=jnp.array(int(st.reason)),
        )
        self.snapshots[0] = [s for s in point.snapshots if s.event <= n]
        self.stop_override[0] = point.stop_override or None

    # ------------------------------------------------------------------ stepping

    @property
    def finished(self) -> bool:
        """Every lane has stopped (on its own condition or a host-side override)."""
        return all(bool(self._done[b]) or self.stop_override[b] is not None for b in range(self.B))

    def n_events(self, lane: int = 0) -> int:
        return len(self.columns[lane]["cell"])

    def step(self) -> list[NewEvent]:
        """Advance every running lane to its next flip; returns the flips made.

        Raises :class:`FloatingPointError` on non-finite displacements and
        :class:`NonConvergenceError` (with ``on_nonconvergence="raise"``); the runner then
        still holds the state before this step.
        """
        if self.finished:
            return []
        new_state, rec = self._step(self.state, self._gamma_in, self.params, self.stops)
        rec = jax.device_get(rec)
        if self.machine:
            rec = self._slots.run_record(rec, self._done)
        if not self.batched:
            rec = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], rec)
        lanes = [b for b in range(self.B) if self.stop_override[b] is None]
        for b in lanes:
            r = _lane(rec, b)
            k = self.n_events(b)
            if not r.finite:
                raise FloatingPointError(
                    f"lane {b + self.lane_offset}: non-finite displacements in the relaxation "
                    f"at event {k} "
                    f"(p = {float(r.p):.9g}, cell {int(r.cell)}); the run is stopped"
                )
            if r.flipped and self.on_nonconvergence == "raise" and not _converged(r):
                raise NonConvergenceError(self._nonconv_msg(b, k, r))
        self.state = new_state
        self.last_record = rec
        out = []
        for b in lanes:
            r = _lane(rec, b)
            if not r.flipped:
                continue
            cols = self.columns[b]
            for name, _ in COLUMNS:
                cols[name].append(getattr(r, name))
            k = self.n_events(b)
            if not _converged(r):
                warnings.warn(
                    self._nonconv_msg(b, k - 1, r), RuntimeWarning, stacklevel=self.warn_stacklevel
                )
                if self.on_nonconvergence == "stop":
                    self.stop_override[b] = "nonconverged"
            snap = None
            if self.snapshot_every is not None and k % self.snapshot_every == 0:
                snap = self.snapshot(b)
                self.snapshots[b].append(snap)
            out.append(NewEvent(b, k - 1, r, snap))
        self._done = np.atleast_1d(np.asarray(rec.done)).copy()
        if self.machine:
            ended = [
                bool(self._done[b]) or self.stop_override[b] is not None for b in range(self.B)
            ]
            self.state, self._gamma_in = self._slots.refill(
                self.state, self._gamma_in, ended, self.params
            )
        return out

    def _nonconv_msg(self, b, k, r):
        return (
            f"lane {b + self.lane_offset}: relaxation did not converge at event {k} "
            f"(p = {float(r.p):.9g}, cell {int(r.cell)}, max|grad| = "
            f"{float(r.grad_norm):.3g} > gtol = {self.relax_options.gtol:g})"
        )

    # ------------------------------------------------------------------ state out

    @property
    def _event_state(self) -> InvasionState:
        # The lanes at their last event boundary (the machine also holds events in progress).
        return self._slots.event_states(self.state.event) if self.machine else self.state

    def lane_state(self, lane: int = 0) -> InvasionState:
        """The lane's current :class:`InvasionState` as NumPy values."""
        st = jax.device_get(self._event_state)
        if self.batched:
            return _lane(st, lane)
        return jax.tree_util.tree_map(np.asarray, st)

    def snapshot(self, lane: int = 0) -> Snapshot:
        """The lane's current state as a :class:`Snapshot`."""
        st = self.lane_state(lane)
        k = self.n_events(lane)
        return Snapshot(k, float(st.p_index) * self.dp, int(st.p_index), st.u, st.phi)

    def stop_reason(self, lane: int = 0) -> str:
        """``"running"`` while the lane goes on, else why it stopped."""
        if self.stop_override[lane] is not None:
            return self.stop_override[lane]
        return STOP_REASONS[int(self.lane_state(lane).reason)]

    def resume_point(self, lane: int = 0) -> ResumePoint:
        """Everything needed to continue this lane later (see :class:`ResumePoint`)."""
        cols = {name: np.asarray(self.columns[lane][name], dtype=dtype) for name, dtype in COLUMNS}
        return ResumePoint(
            state=self.lane_state(lane),
            columns=cols,
            snapshots=list(self.snapshots[lane]),
            onset_index=self.onset_index,
            stop_override=self.stop_override[lane],
        )

    def results(self, *, interrupted: bool = False) -> list[SimulationResult]:
        """One :class:`SimulationResult` per lane for the state reached so far.

        The final state is always the last snapshot. A lane still running gets the stop reason
        ``"interrupted"`` when ``interrupted`` and ``"running"`` otherwise.
        """
        out = []
        for b in range(self.B):
            st = self.lane_state(b)
            reason = self.stop_reason(b)
            if reason == "running" and interrupted:
                reason = "interrupted"
            snaps = list(self.snapshots[b])
            final = self.snapshot(b)
            if not snaps or snaps[-1].event != final.event:
                snaps.append(final)
            out.append(
                make_result(
                    self.lattice,
                    self.params,
                    self.gamma_b[b],
                    self.columns[b],
                    st,
                    reason,
                    snaps,
                    self.onset_index,
                    self.relax_options.solver,
                    self.relax_options.gtol,
                    versions(),
                )
            )
        return out


def _converged(r) -> bool:
    return bool(r.converged and r.p_steps_converged)


def _run(
    lattice, gamma_b, params, options: RunOptions, *, batched, progress, workers=None, **inputs
):
    """One :class:`Runner` (one lane, or the vmapped lanes) stepped to its end, or, given
    ``workers``, one single-lane Runner per lane on that many host threads
    (:func:`jaxcrack.lanes.run_to_end`: no lane waits for another, and each lane is bit for bit
    the :func:`simulate` run of its gamma, the same compiled program on the same inputs)."""
    if isinstance(params, Params) and is_concrete(params):
        warn_gamma_range(gamma_b, params.dgamma)
    if workers is None:
        g = gamma_b if batched else gamma_b[0]
        runners = [Runner(lattice, g, params, options=options, batched=batched, **inputs)]
        runners[0].warn_stacklevel = 4  # step -> _run -> simulate -> the user's call
    else:
        runners = [Runner(lattice, g, params, options=options, **inputs) for g in gamma_b]
        for b, r in enumerate(runners):
            r.lane_offset = b
    bar = None
    if sys.stderr.isatty() if progress is None else bool(progress):
        from tqdm.auto import tqdm

        n = 1 if workers is None else len(runners)
        total = None if options.max_events is None else n * options.max_events
        desc = "jaxcrack" if n == 1 else f"jaxcrack x{n}"
        bar = tqdm(total=total, unit="event", desc=desc, dynamic_ncols=True)
    try:
        if workers is not None:
            run_to_end(runners, workers, None if bar is None else bar.update)
        else:
            while not runners[0].finished:
                runners[0].step()
                if bar is not None:
                    rec = runners[0].last_record
                    bar.update(int(np.sum(rec.flipped[:1])))
                    bar.set_postfix(progress_fields(_lane(rec, 0), params), refresh=False)
    finally:
        if bar is not None:
            bar.close()
    return [res for r in runners for res in r.results()]


def progress_fields(r, params) -> dict:
    """The progress-bar fields of one lane's :class:`StepRecord`: p, (p-1)/dgamma, dry
    fraction, X_max and the solver iterations of the last relaxation."""
    return dict(
        p=f"{float(r.p):.6f}",
        **{"(p-1)/dg": f"{(float(r.p) - 1) / float(params.dgamma):.3f}"},
        dry=f"{float(r.dry_fraction):.4f}",
        Xmax=f"{float(r.X_max):.3f}",
        it=int(r.iterations),
    )


def simulate(
    lattice,
    gamma,
    params,
    *,
    stop_depth=None,
    stop_dry_fraction=None,
    max_events=None,
    p_max=None,
    solver=_DEFAULTS.solver,
    gtol=_DEFAULTS.gtol,
    maxiter=None,
    snapshot_every=None,
    on_nonconvergence=_DEFAULTS.on_nonconvergence,
    progress=None,
    start=_DEFAULTS.start,
    initial_phi=None,
    p_start=None,
    p_search=_DEFAULTS.p_search,
):
    """Run the drying invasion on one lattice until a stop condition holds.

    Returns a :class:`~jaxcrack.results.SimulationResult`.
    """
    require_x64()
    options = RunOptions(
        stop_depth, stop_dry_fraction, max_events, p_max, solver, gtol, maxiter,
        snapshot_every, on_nonconvergence, start, p_search,
    )  # fmt: skip
    g = check_gamma(gamma, lattice) if isinstance(lattice, TriangularLattice) else gamma
    return _run(
        lattice,
        np.asarray(g)[None],
        params,
        options,
        batched=False,
        progress=progress,
        initial_phi=initial_phi,
        p_start=p_start,
    )[0]


def simulate_batch(
    lattice,
    gammas,
    params,
    *,
    stop_depth=None,
    stop_dry_fraction=None,
    max_events=None,
    p_max=None,
    solver=_DEFAULTS.solver,
    gtol=_DEFAULTS.gtol,
    maxiter=None,
    snapshot_every=None,
    on_nonconvergence=_DEFAULTS.on_nonconvergence,
    progress=None,
    start=_DEFAULTS.start,
    shard=None,
    initial_phi=None,
    p_start=None,
    p_search=_DEFAULTS.p_search,
    lanes="vmap",
    workers=None,
    slots=None,
):
    """Run ``B`` lanes (one per row of ``gammas`` ``(B, M)``), all with the same ``params``
    and options. Each lane stops on its own condition. Returns a list of ``B``
    :class:`~jaxcrack.results.SimulationResult`.

    ``lanes="vmap"`` (default): one vmapped step for all lanes, which run in lockstep (every
    loop of a step runs until its slowest lane is done). All lanes start at the earliest lane's
    onset; each result equals the run :func:`simulate` gives for that gamma with the same
    ``start`` grid index. With several local devices (GPUs, or CPU devices forced by
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N``) the lanes are split over them with
    ``jax.shard_map`` over a one-axis mesh named ``"seeds"``; each device vmaps its block.
    ``shard=False`` keeps everything on one device; see :func:`~jaxcrack.step.seed_shards`.

    ``lanes="threads"``: each lane is its own single-lane run on one of ``workers`` host
    threads (default: one per CPU core this process may use, at most ``B``); a lane waits for
    no other lane, and each result is bit for bit ``simulate(lattice, gammas[b], params,
    ...)``. On a CPU this is the faster mode (docs/benchmarks.md, "Lanes on threads"); on a GPU
    vmapped lanes fill the device and threads do not.

    ``lanes="machine"``: one compiled program for all lanes, as ``"vmap"``, but without
    lockstep: each lane runs its own phase (one gradient evaluation per trip of one flat loop,
    :mod:`jaxcrack.machine`), so no lane waits for another's relaxation, pressure search or
    line search. Each lane makes the flips of its :func:`simulate` run (equal to rounding).
    This works for the L-BFGS first stage of ``"lbfgs"``, ``"plbfgs"``, ``"plbfgs-strip"``
    and ``"auto"``. The other solvers run each lane's event whole, one lane after another. It
    runs on one device and is meant for GPUs: on a CPU a vmapped trip costs as much as its
    lanes run one by one (docs/benchmarks.md, "Lanes as a per-lane state machine"). ``slots``
    (``lanes="machine"`` only; default ``B``): how many lanes run at once; a lane whose run
    has ended takes the next run, so an ensemble larger than the batch keeps every lane busy.
    """
    require_x64()
    if lanes not in LANE_MODES:
        raise ValueError(f"lanes must be one of {LANE_MODES}, got {lanes!r}")
    if workers is not None:
        if lanes != "threads":
            raise ValueError("workers is for lanes='threads' only")
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if slots is not None and lanes != "machine":
        raise ValueError("slots is for lanes='machine' only")
    if lanes != "vmap" and shard:
        raise ValueError("shard=True splits vmapped lanes over devices: use lanes='vmap'")
    options = RunOptions(
        stop_depth, stop_dry_fraction, max_events, p_max, solver, gtol, maxiter,
        snapshot_every, on_nonconvergence, start, p_search,
    )  # fmt: skip
    g = (
        check_gamma(gammas, lattice, batched=True)
        if isinstance(lattice, TriangularLattice)
        else gammas
    )
    threads = lanes == "threads"
    return _run(
        lattice,
        np.asarray(g),
        params,
        options,
        batched=not threads,
        progress=progress,
        workers=int(workers or cpu_cores()) if threads else None,
        shard=shard,
        initial_phi=initial_phi,
        p_start=p_start,
        **({"machine": True, "slots": slots} if lanes == "machine" else {}),
    )


simulate.__doc__ += RUN_ARGS_DOC
simulate_batch.__doc__ += RUN_ARGS_DOC
