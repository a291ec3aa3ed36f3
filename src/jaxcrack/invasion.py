"""Invasion of air (P2/P3): the flip rule, a jitted event step, and the Python-level driver.

One call of the jitted step advances a lane to its next event:

1. while no interface cell is unstable: raise ``p`` by one grid step ``dp`` and relax (P1);
   the warm start is the old state scaled by ``(p_new/p_old)^(1/nu)``, which is the exact
   relaxed state of the homogeneous energy at fixed phi, so these relaxations are short;
2. flip the most unstable interface cell (largest ``|s_m|``, eq. wet/dry rule:elastic) and
   relax again.

A wet interface cell is a wet cell sharing an edge with a dry cell or with the top surface; a
dry interface cell is a dry cell sharing an edge with a wet cell. A wet one is unstable for
``s_m >= 0``, a dry one for ``s_m < 0``. Pressures live on the grid ``p_n = n dp``.

The step is a pure function of an immutable :class:`InvasionState`; ``phi`` is a float mask so
nothing retraces as cells flip. :func:`simulate_batch` vmaps the same step over lanes, which run
in lockstep; each lane stops on its own condition and then idles. With several local devices the
lanes are split over them (``jax.shard_map`` over a mesh axis ``"seeds"``), each device vmapping
its own block.

:class:`Runner` is the host-side driver behind both: it validates the inputs, calls the step
once per event and keeps the event table. Between two calls the run sits at an event boundary,
where a caller may stop, write the new events, or save a :class:`ResumePoint` and continue later
bit for bit (:mod:`jaxcrack.io` builds crash-safe run directories on it).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import analytic
from ._checks import check_positive, check_range, is_concrete, require_x64
from .disorder import check_gamma
from .energy import free_to_full, full_to_free, margins
from .lattice import TriangularLattice
from .observables import Observables, observables
from .params import Params
from .relax import DEFAULT_GTOL, check_solver_options, relax_free

__all__ = [
    "InvasionState",
    "StepRecord",
    "Events",
    "Snapshot",
    "SimulationResult",
    "NonConvergenceError",
    "STOP_REASONS",
    "interface_masks",
    "most_unstable",
    "initial_state",
    "initial_crack",
    "check_initial_phi",
    "advance",
    "simulate",
    "simulate_batch",
    "seed_shards",
    "Runner",
    "ResumePoint",
    "NewEvent",
    "COLUMNS",
    "EVENT_COLUMNS",
    "OBSERVABLE_COLUMNS",
    "make_result",
    "progress_fields",
]

STOP_REASONS = (
    "running",
    "stop_depth",
    "stop_dry_fraction",
    "p_max",
    "max_events",
    "all_dry",
    "nonfinite",
    "nonconverged",
    # Host side only (jaxcrack.io): stopped by the user / ended by an error.
    "interrupted",
    "failed",
)
_R = {name: k for k, name in enumerate(STOP_REASONS)}
DEFAULT_P_MAX_DGAMMAS = 20.0


class NonConvergenceError(RuntimeError):
    """A relaxation did not reach ``gtol`` and the run was told to raise."""


class InvasionState(NamedTuple):
    """State of one lane between events (immutable pytree).

    u: ``(N, 2)`` relaxed displacements; phi: ``(M,)`` float 0/1; p_index: int, ``p = p_index dp``;
    n_events: flips so far; done: the lane has stopped; reason: index into :data:`STOP_REASONS`.
    """

    u: jax.Array
    phi: jax.Array
    p_index: jax.Array
    n_events: jax.Array
    done: jax.Array
    reason: jax.Array


class StepRecord(NamedTuple):
    """What one call of :func:`advance` did (scalars per lane)."""

    flipped: jax.Array
    p_index: jax.Array
    p: jax.Array
    cell: jax.Array
    dry: jax.Array
    margin: jax.Array
    iterations: jax.Array
    grad_evals: jax.Array
    grad_norm: jax.Array
    converged: jax.Array
    p_steps: jax.Array
    p_step_grad_evals: jax.Array
    p_steps_converged: jax.Array
    dry_fraction: jax.Array
    X_max: jax.Array
    X_0: jax.Array
    X_1: jax.Array
    finite: jax.Array
    done: jax.Array
    reason: jax.Array


class _Stops(NamedTuple):
    stop_depth: jax.Array
    stop_dry_fraction: jax.Array
    p_max_index: jax.Array
    max_events: jax.Array


@dataclasses.dataclass(frozen=True)
class _Config:
    solver: str
    gtol: float
    maxiter: int | None


def interface_masks(lattice: TriangularLattice, phi):
    """``(wet_interface, dry_interface)``, each ``(M,)`` bool.

    Wet interface: wet and sharing an edge with a dry cell or with the top surface.
    Dry interface: dry and sharing an edge with a wet cell. Bottom edges have no neighbour
    (the bottom reflects phi).
    """
    nbr = jnp.asarray(lattice.neighbors)
    has = jnp.asarray(lattice.neighbor_mask)
    dry = phi > 0.5
    nbr_dry = jnp.any(has & dry[jnp.maximum(nbr, 0)], axis=1)
    nbr_wet = jnp.any(has & ~dry[jnp.maximum(nbr, 0)], axis=1)
    wet_if = ~dry & (jnp.asarray(lattice.top_cells) | nbr_dry)
    dry_if = dry & nbr_wet
    return wet_if, dry_if


def most_unstable(lattice: TriangularLattice, u, phi, p, gamma):
    """The flip candidate: ``(any_unstable, cell, margin)``.

    Among unstable interface cells, the one with the largest ``|s_m|`` (lowest index on ties).
    """
    s = margins(lattice, u, p, gamma)
    wet_if, dry_if = interface_masks(lattice, phi)
    unstable = (wet_if & (s >= 0)) | (dry_if & (s < 0))
    score = jnp.where(unstable, jnp.abs(s), -1.0)
    m = jnp.argmax(score)
    return score[m] >= 0, m, s[m]


def _relax_u(lattice, cfg, u, phi, p, params):
    x, info = relax_free(
        lattice, full_to_free(lattice, u), phi, p, params, cfg.solver, cfg.gtol, cfg.maxiter
    )
    return free_to_full(lattice, x), info


def advance(lattice, cfg: _Config, state: InvasionState, gamma, params: Params, stops: _Stops):
    """Advance one lane to its next flip (pure; see the module docstring).

    Returns ``(new_state, StepRecord)``. A lane that is already done is returned unchanged.
    """
    dp = params.dp
    active = ~state.done

    def p_of(k):
        return k.astype(jnp.float64) * dp

    any0, _, _ = most_unstable(lattice, state.u, state.phi, p_of(state.p_index), gamma)
    has_wet = jnp.any(state.phi < 0.5)

    # (P2) raise p until some interface cell is unstable.
    def cond(c):
        u, k, any_u, n, nge, conv, finite = c
        return active & has_wet & ~any_u & finite & (k < stops.p_max_index)

    def body(c):
        u, k, any_u, n, nge, conv, finite = c
        k_new = k + 1
        p_old, p_new = p_of(k), p_of(k_new)
        scale = jnp.where(
            p_old > 0, (p_new / jnp.where(p_old > 0, p_old, 1.0)) ** (1 / params.nu), 1.0
        )
        u, info = _relax_u(lattice, cfg, u * scale, state.phi, p_new, params)
        any_u, _, _ = most_unstable(lattice, u, state.phi, p_new, gamma)
        finite = jnp.all(jnp.isfinite(u))
        return (u, k_new, any_u, n + 1, nge + info.grad_evals, conv & info.converged, finite)

    c0 = (
        state.u,
        state.p_index,
        any0,
        jnp.array(0),
        jnp.array(0),
        jnp.array(True),
        jnp.array(True),
    )
    u, k, any_u, n_ps, nge_ps, conv_ps, finite = lax.while_loop(cond, body, c0)
    p = p_of(k)

    # (P3) flip the most unstable cell and relax.
    _, cell, margin = most_unstable(lattice, u, state.phi, p, gamma)
    flip = active & any_u & finite
    new_val = 1.0 - state.phi[cell]
    phi = jnp.where(flip, state.phi.at[cell].set(new_val), state.phi)

    def do_relax(u):
        return _relax_u(lattice, cfg, u, phi, p, params)

    def no_relax(u):
        z = jnp.array(0)
        return u, type(_relax_u(lattice, cfg, u, phi, p, params)[1])(
            z, z, jnp.zeros((), jnp.float64), jnp.array(True)
        )

    u_new, info = lax.cond(flip, do_relax, no_relax, u)
    finite = finite & jnp.all(jnp.isfinite(u_new))
    n_events = state.n_events + flip.astype(state.n_events.dtype)
    obs: Observables = observables(lattice, phi)

    reason = jnp.array(_R["running"])
    reason = jnp.where(active & has_wet & ~any_u & (k >= stops.p_max_index), _R["p_max"], reason)
    reason = jnp.where(flip & (n_events >= stops.max_events), _R["max_events"], reason)
    reason = jnp.where(
        flip & (obs.dry_fraction >= stops.stop_dry_fraction), _R["stop_dry_fraction"], reason
    )
    reason = jnp.where(flip & (obs.X_max >= stops.stop_depth), _R["stop_depth"], reason)
    reason = jnp.where(active & ~jnp.any(phi < 0.5), _R["all_dry"], reason)
    reason = jnp.where(active & ~finite, _R["nonfinite"], reason)
    reason = jnp.where(active, reason, state.reason)
    done = state.done | (reason != _R["running"])

    new_state = InvasionState(
        u=jnp.where(active, u_new, state.u),
        phi=phi,
        p_index=jnp.where(active, k, state.p_index),
        n_events=n_events,
        done=done,
        reason=reason,
    )
    record = StepRecord(
        flipped=flip,
        p_index=k,
        p=p,
        cell=cell,
        dry=new_val.astype(jnp.int8),
        margin=margin,
        iterations=info.iterations,
        grad_evals=info.grad_evals,
        grad_norm=info.grad_norm,
        converged=info.converged,
        p_steps=n_ps,
        p_step_grad_evals=nge_ps,
        p_steps_converged=conv_ps,
        dry_fraction=obs.dry_fraction,
        X_max=obs.X_max,
        X_0=obs.X_0,
        X_1=obs.X_1,
        finite=finite,
        done=done,
        reason=reason,
    )
    return new_state, record


SEED_AXIS = "seeds"


def _seed_mesh(n_shards: int):
    return jax.make_mesh((n_shards,), (SEED_AXIS,), devices=jax.local_devices()[:n_shards])


def _over_lanes(f, batched: bool, n_shards: int):
    """vmap ``f(lane_a, lane_b, shared_c, shared_d)`` over its first two arguments, and with
    ``n_shards > 1`` split the lanes over that many local devices with ``shard_map``: each
    device vmaps its own block of lanes. Each block then runs its own while-loops, so a device
    whose lanes converge early does not wait inside the step for the others, and the
    projected-Newton ``pure_callback`` runs on the host thread of each device."""
    if not batched:
        return jax.jit(f)
    f = jax.vmap(f, in_axes=(0, 0, None, None))
    if n_shards == 1:
        return jax.jit(f)
    P = jax.sharding.PartitionSpec
    mesh = _seed_mesh(n_shards)
    stepped = jax.jit(
        jax.shard_map(
            f,
            mesh=mesh,
            in_specs=(P(SEED_AXIS), P(SEED_AXIS), P(), P()),
            out_specs=P(SEED_AXIS),
            check_vma=False,
        )
    )
    on_lanes = jax.sharding.NamedSharding(mesh, P(SEED_AXIS))
    shared = jax.sharding.NamedSharding(mesh, P())

    # shard_map wants its inputs laid out as its specs say; after the first call the state
    # already is, and device_put is then a no-op.
    def call(a, b, c, d):
        a, b = jax.device_put((a, b), on_lanes)
        c, d = jax.device_put((c, d), shared)
        return stepped(a, b, c, d)

    call.jitted = stepped
    return call


@functools.cache
def _compiled_advance(lattice, cfg, batched, n_shards=1):
    return _over_lanes(functools.partial(advance, lattice, cfg), batched, n_shards)


@functools.cache
def _compiled_relax(lattice, cfg, batched, n_shards=1):
    def f(u, phi, p, params):
        return _relax_u(lattice, cfg, u, phi, p, params)

    return _over_lanes(f, batched, n_shards)


def seed_shards(n_lanes: int, shard: bool | None = None) -> int:
    """How many local devices :func:`simulate_batch` splits ``n_lanes`` lanes over.

    ``shard=None`` (default) uses every local device when there are several and one otherwise;
    ``False`` forces one device (plain vmap); ``True`` asks for all local devices. Never more
    devices than lanes. Lanes are padded to a multiple of the device count with idle copies.
    """
    if shard is not None and not isinstance(shard, bool):
        raise ValueError(f"shard must be None, True or False, got {shard!r}")
    n_dev = jax.local_device_count()
    if shard is False or n_dev == 1:
        return 1
    return max(1, min(n_dev, int(n_lanes)))


def initial_state(lattice, gamma, params, p_index, *, start="onset", phi=None):
    """The state at grid index ``p_index`` before any event: the all-wet uniaxial state of
    eq. (Ua) (``start="onset"``) or the undeformed lattice (``start="zero"``), with the dry
    cells of ``phi`` (``(M,)`` 0/1 mask, default all wet; only with ``start="zero"``)."""
    p = p_index * params.dp
    if start == "onset":
        u = analytic.uniaxial_displacement(lattice, p, params.K, params.G, params.nu)
    else:
        u = jnp.zeros((lattice.num_vertices, 2))
    return InvasionState(
        u=u,
        phi=jnp.zeros(lattice.num_cells) if phi is None else jnp.asarray(phi, dtype=jnp.float64),
        p_index=jnp.asarray(p_index, dtype=jnp.int64),
        n_events=jnp.array(0, dtype=jnp.int64),
        done=jnp.array(False),
        reason=jnp.array(_R["running"]),
    )


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


class Events(NamedTuple):
    """Every flip of a run, as NumPy arrays of length ``n_events``.

    p: pressure of the flip; p_index: its grid index; cell: flipped cell; dry: new state (1 dry,
    0 wet); margin: ``s_m`` before the flip; iterations, grad_evals, grad_norm, converged: the
    relaxation after the flip; p_steps, p_step_grad_evals, p_steps_converged: the pressure steps
    (and their relaxations) that preceded the flip.
    """

    p: np.ndarray
    p_index: np.ndarray
    cell: np.ndarray
    dry: np.ndarray
    margin: np.ndarray
    iterations: np.ndarray
    grad_evals: np.ndarray
    grad_norm: np.ndarray
    converged: np.ndarray
    p_steps: np.ndarray
    p_step_grad_evals: np.ndarray
    p_steps_converged: np.ndarray


class Snapshot(NamedTuple):
    """The state after ``event`` flips: u ``(N, 2)``, phi ``(M,)``, p."""

    event: int
    p: float
    p_index: int
    u: np.ndarray
    phi: np.ndarray


@dataclasses.dataclass
class SimulationResult:
    """Outcome of :func:`simulate` (one lane).

    events: :class:`Events`; observables: :class:`~jaxcrack.observables.Observables` of arrays,
    one entry per event (after the flip); phi, u, p, p_index: final state; stop_reason: one of
    :data:`STOP_REASONS`; snapshots: list of :class:`Snapshot`; onset_index: grid index the run
    started from.
    """

    lattice: TriangularLattice
    params: Params
    gamma: np.ndarray
    events: Events
    observables: Observables
    phi: np.ndarray
    u: np.ndarray
    p: float
    p_index: int
    stop_reason: str
    snapshots: list
    onset_index: int
    solver: str
    gtol: float
    versions: dict

    @property
    def n_events(self) -> int:
        return int(self.events.cell.shape[0])

    @property
    def all_converged(self) -> bool:
        return bool(np.all(self.events.converged) and np.all(self.events.p_steps_converged))


def _versions():
    import jaxlib

    from . import __version__

    return {
        "jaxcrack": __version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "x64": bool(jax.config.read("jax_enable_x64")),
        "backend": jax.default_backend(),
    }


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------


def _validate_run(
    lattice,
    params,
    stop_depth,
    stop_dry_fraction,
    max_events,
    p_max,
    snapshot_every,
    on_nonconvergence,
    start,
):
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
    if stop_depth is not None:
        check_range("stop_depth", stop_depth, 0.0, 1.0, closed=(False, True))
    if stop_dry_fraction is not None:
        check_range("stop_dry_fraction", stop_dry_fraction, 0.0, 1.0, closed=(False, True))
    if max_events is not None and (
        isinstance(max_events, bool)
        or not isinstance(max_events, (int, np.integer))
        or max_events < 1
    ):
        raise ValueError(f"max_events must be an integer >= 1, got {max_events!r}")
    if p_max is not None:
        check_positive("p_max", p_max)
    if snapshot_every is not None and (
        isinstance(snapshot_every, bool)
        or not isinstance(snapshot_every, (int, np.integer))
        or snapshot_every < 1
    ):
        raise ValueError(f"snapshot_every must be an integer >= 1, got {snapshot_every!r}")
    if on_nonconvergence not in ("warn", "raise", "stop"):
        raise ValueError(
            f"on_nonconvergence must be 'warn', 'raise' or 'stop', got {on_nonconvergence!r}"
        )
    if start not in ("onset", "zero"):
        raise ValueError(f"start must be 'onset' or 'zero', got {start!r}")


def check_initial_phi(initial_phi, lattice, start, p_max, resume, p_start=None):
    """Validate an initial dry region: ``None`` or an ``(M,)`` mask of 0 and 1 (NumPy, float64).

    An initial dry region (an initial crack, Sec. V C of the paper) needs ``start="zero"`` (the
    uniaxial state of eq. (Ua) is not the relaxed state around it) and an explicit ``p_max``
    (the pristine onset pressure no longer bounds the run). ``p_start`` (``>= 0``, at most
    ``p_max``) is allowed only with it.
    """
    if initial_phi is None:
        if p_start is not None:
            raise ValueError("p_start is only used with initial_phi (an initial dry region)")
        return None
    if p_start is not None:
        check_range("p_start", p_start, 0.0, np.inf, closed=(True, False))
        if p_max is not None and p_start > p_max:
            raise ValueError(f"p_start = {p_start:g} exceeds p_max = {p_max:g}")
    if resume is not None:
        raise ValueError("initial_phi cannot be combined with resume (the resume point has phi)")
    phi = np.asarray(initial_phi, dtype=np.float64)
    if phi.shape != (lattice.num_cells,):
        raise ValueError(
            f"initial_phi must have shape ({lattice.num_cells},) (one value per cell), "
            f"got {phi.shape}"
        )
    if not np.all((phi == 0.0) | (phi == 1.0)):
        raise ValueError("initial_phi must hold only 0 (wet) and 1 (dry)")
    if phi.min() == 1.0:
        raise ValueError("initial_phi marks every cell dry; nothing is left to invade")
    if start != "zero":
        raise ValueError(
            f"initial_phi needs start='zero' (relax from the undeformed lattice), got {start!r}"
        )
    if p_max is None:
        raise ValueError(
            "initial_phi needs an explicit p_max: the pristine onset pressure does not bound a "
            "run that starts with a dry region"
        )
    return phi


def initial_crack(lattice: TriangularLattice, depth: float, y0: float | None = None):
    """A straight initial crack: an ``(M,)`` float 0/1 mask of a one-cell-wide directed path.

    The path starts at the top-surface cell nearest to ``y = y0`` (default the middle,
    ``ny/2``) and steps each time to the deeper edge neighbour whose centroid lies nearest to
    that vertical line, so it zigzags straight down like the one-dimensional paths of Fig. 8.
    It keeps the cells whose centroid depth is below ``depth`` (lattice units,
    ``0 < depth <= H``). Pass it as ``initial_phi`` to :func:`simulate`.
    """
    check_range("depth", depth, 0.0, lattice.H, closed=(False, True))
    ny = lattice.ny
    y0 = ny / 2.0 if y0 is None else float(y0)
    x, y = lattice.centroids[:, 0], lattice.centroids[:, 1]
    off = np.abs((y - y0 + ny / 2.0) % ny - ny / 2.0)
    top = np.flatnonzero(lattice.top_cells)
    m = int(top[np.argmin(off[top])])
    phi = np.zeros(lattice.num_cells)
    while x[m] < depth:
        phi[m] = 1.0
        nb = lattice.neighbors[m][lattice.neighbor_mask[m]]
        nb = nb[x[nb] > x[m]]
        if nb.size == 0:  # the bottom strip
            break
        m = int(nb[np.argmin(off[nb])])
    return phi


def _start_index(lattice, gamma_b, params, start):
    """Grid index to start from, shared by all lanes (the earliest lane's onset minus one)."""
    K, G, nu, dp = (float(params.K), float(params.G), params.nu, float(params.dp))
    gmin = float(np.min(gamma_b[:, lattice.top_cells]))
    gmin_all = np.min(gamma_b[:, lattice.top_cells], axis=1)
    drive = float(analytic.max_invasion_drive(K, G, nu))
    if np.any(drive < gmin_all):
        raise ValueError(
            f"K + G = {K + G:g} is below the hardness condition for air invasion "
            f"(eq. hardness condition): p (1 + U_a(p)) never exceeds {drive:.6g} < min surface "
            f"gamma {float(np.max(gmin_all)):.6g}, so air never invades. Need K + G >= about "
            f"{float(analytic.hardness_threshold(float(params.dgamma), nu)):.6g}."
        )
    if start == "zero":
        return 0
    n0 = analytic._np_onset_index(K, G, dp, gmin, nu)
    return max(n0 - 1, 0)


# Per-event columns kept by the driver: the event table (Events, less ``p`` which is
# ``p_index * dp``) and the observables after each flip. Names are StepRecord fields.
EVENT_COLUMNS = (
    ("p_index", np.int64),
    ("cell", np.int64),
    ("dry", np.int8),
    ("margin", np.float64),
    ("iterations", np.int64),
    ("grad_evals", np.int64),
    ("grad_norm", np.float64),
    ("converged", np.bool_),
    ("p_steps", np.int64),
    ("p_step_grad_evals", np.int64),
    ("p_steps_converged", np.bool_),
)
OBSERVABLE_COLUMNS = (
    ("dry_fraction", np.float64),
    ("X_max", np.float64),
    ("X_0", np.float64),
    ("X_1", np.float64),
)
COLUMNS = EVENT_COLUMNS + OBSERVABLE_COLUMNS


class ResumePoint(NamedTuple):
    """Everything a single-lane :class:`Runner` needs to continue a run after ``n`` events.

    state: :class:`InvasionState` of NumPy values (one lane) after ``n = state.n_events`` flips;
    columns: ``{name: (n,) array}`` for every name in :data:`COLUMNS`; snapshots: the
    :class:`Snapshot` list kept so far (events ``<= n``); onset_index: the grid index the run
    started from (checked against the one recomputed from params and gamma); stop_override:
    ``None`` or a host-side stop reason (``"nonconverged"``).
    """

    state: InvasionState
    columns: dict
    snapshots: list
    onset_index: int
    stop_override: str | None = None


class NewEvent(NamedTuple):
    """One flip reported by :meth:`Runner.step`: lane, event index (0-based), the lane's
    :class:`StepRecord` (NumPy scalars) and the :class:`Snapshot` taken after it, if any."""

    lane: int
    index: int
    record: StepRecord
    snapshot: Snapshot | None


def _lane(tree, b):
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[b], tree)


class Runner:
    """The step-by-step driver behind :func:`simulate` and :func:`simulate_batch`.

    Build it with the same arguments as :func:`simulate` (all inputs are validated here, before
    anything is compiled), then call :meth:`step` until :attr:`finished`; each call advances
    every running lane to its next flip (one jitted call) and returns the flips as
    :class:`NewEvent`. Between two calls the run is at an event boundary: a caller may stop
    there (a stop flag), write the events, or save :meth:`resume_point` and later continue the
    run exactly with ``Runner(..., resume=point)``. :meth:`results` gives the
    :class:`SimulationResult` list at any boundary.

    Resuming is bitwise exact on one machine: the continued run executes the same compiled step
    on the same float64 inputs as the uninterrupted one.
    """

    def __init__(
        self,
        lattice,
        gamma,
        params,
        *,
        batched=False,
        stop_depth=None,
        stop_dry_fraction=None,
        max_events=None,
        p_max=None,
        solver="auto",
        gtol=DEFAULT_GTOL,
        maxiter=None,
        snapshot_every=None,
        on_nonconvergence="warn",
        start="onset",
        resume: ResumePoint | None = None,
        shard: bool | None = None,
        initial_phi=None,
        p_start=None,
    ):
        require_x64()
        if isinstance(lattice, TriangularLattice):
            gamma = check_gamma(gamma, lattice, batched=batched)
            initial_phi = check_initial_phi(initial_phi, lattice, start, p_max, resume, p_start)
        gamma_b = np.asarray(gamma) if batched else np.asarray(gamma)[None]
        _validate_run(
            lattice,
            params,
            stop_depth,
            stop_dry_fraction,
            max_events,
            p_max,
            snapshot_every,
            on_nonconvergence,
            start,
        )
        check_solver_options(solver, gtol, maxiter)
        if resume is not None and batched:
            raise ValueError("resume is supported for single-lane runs only (batched=False)")
        self.lattice = lattice
        self.params = params
        self.gamma_b = gamma_b
        self.batched = bool(batched)
        self.B = gamma_b.shape[0]
        self.n_shards = seed_shards(self.B, shard) if self.batched else 1
        # Idle copies of the last lane fill the final device's block (they start done).
        self._n_lanes = -(-self.B // self.n_shards) * self.n_shards
        self.cfg = _Config(solver, float(gtol), maxiter)
        self.snapshot_every = snapshot_every
        self.on_nonconvergence = on_nonconvergence
        self.initial_phi = initial_phi
        if initial_phi is None:
            self.onset_index = _start_index(lattice, gamma_b, params, start)
        else:
            # A dry region can grow at pressures far below the pristine onset, and even where
            # the hardness condition forbids the first invasion (paper, Sec. V C).
            self.onset_index = int(np.floor(float(p_start or 0.0) / float(params.dp) + 1e-9))
        self.dp = dp = float(params.dp)
        if p_max is None:
            p_onset = float(
                analytic.onset_pressure(
                    float(params.K),
                    float(params.G),
                    nu=params.nu,
                    gamma_min=float(np.min(gamma_b[:, lattice.top_cells])),
                )
            )
            p_max = p_onset + DEFAULT_P_MAX_DGAMMAS * float(params.dgamma)
        self.p_max = float(p_max)
        self.p_max_index = int(np.floor(p_max / dp + 1e-9))
        if self.p_max_index < self.onset_index:
            raise ValueError(
                f"p_max = {p_max:g} lies below the onset of invasion "
                f"(p = {self.onset_index * dp:g}); nothing would happen"
            )
        self.stops = _Stops(
            stop_depth=jnp.asarray(np.inf if stop_depth is None else float(stop_depth)),
            stop_dry_fraction=jnp.asarray(
                np.inf if stop_dry_fraction is None else float(stop_dry_fraction)
            ),
            p_max_index=jnp.asarray(self.p_max_index, dtype=jnp.int64),
            max_events=jnp.asarray(
                np.iinfo(np.int64).max if max_events is None else int(max_events), dtype=jnp.int64
            ),
        )
        pad = self._n_lanes - self.B
        gamma_j = jnp.asarray(np.concatenate([gamma_b, np.repeat(gamma_b[-1:], pad, axis=0)]))
        self._gamma_in = gamma_j if self.batched else gamma_j[0]
        self._step = _compiled_advance(lattice, self.cfg, self.batched, self.n_shards)
        self.columns = [{name: [] for name, _ in COLUMNS} for _ in range(self.B)]
        self.snapshots = [[] for _ in range(self.B)]
        self.stop_override = [None] * self.B
        self.last_record = None
        self.warn_stacklevel = 2  # non-convergence warnings point at the caller of step()
        if resume is None:
            n0 = self.onset_index
            states = [
                initial_state(lattice, gamma_j[b], params, n0, start=start, phi=initial_phi)
                for b in range(self._n_lanes)
            ]
            state = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
            state = state._replace(done=jnp.arange(self._n_lanes) >= self.B)
            # Polish the analytic start (it is exact when b |U_a| > 1, else this does the work).
            relax_fn = _compiled_relax(lattice, self.cfg, True, self.n_shards)
            u0, _ = relax_fn(state.u, state.phi, n0 * dp, params)
            state = state._replace(u=u0)
            if not self.batched:
                state = jax.tree_util.tree_map(lambda x: x[0], state)
            self.state = state
        else:
            self._load(resume)
        self._done = np.atleast_1d(np.asarray(jax.device_get(self.state.done))).copy()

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
        if not self.batched:
            rec = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], rec)
        lanes = [b for b in range(self.B) if self.stop_override[b] is None]
        for b in lanes:
            r = _lane(rec, b)
            k = self.n_events(b)
            if not r.finite:
                raise FloatingPointError(
                    f"lane {b}: non-finite displacements in the relaxation at event {k} "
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
        return out

    def _nonconv_msg(self, b, k, r):
        return (
            f"lane {b}: relaxation did not converge at event {k} "
            f"(p = {float(r.p):.9g}, cell {int(r.cell)}, max|grad| = "
            f"{float(r.grad_norm):.3g} > gtol = {self.cfg.gtol:g})"
        )

    # ------------------------------------------------------------------ state out

    def lane_state(self, lane: int = 0) -> InvasionState:
        """The lane's current :class:`InvasionState` as NumPy values."""
        st = jax.device_get(self.state)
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
                    self.cfg.solver,
                    self.cfg.gtol,
                    _versions(),
                )
            )
        return out


def _converged(r) -> bool:
    return bool(r.converged and r.p_steps_converged)


def _run(
    lattice,
    gamma_b,
    params,
    *,
    batched,
    stop_depth,
    stop_dry_fraction,
    max_events,
    p_max,
    solver,
    gtol,
    maxiter,
    snapshot_every,
    on_nonconvergence,
    progress,
    start,
    shard=None,
    initial_phi=None,
    p_start=None,
):
    runner = Runner(
        lattice,
        gamma_b if batched else gamma_b[0],
        params,
        batched=batched,
        stop_depth=stop_depth,
        stop_dry_fraction=stop_dry_fraction,
        max_events=max_events,
        p_max=p_max,
        solver=solver,
        gtol=gtol,
        maxiter=maxiter,
        snapshot_every=snapshot_every,
        on_nonconvergence=on_nonconvergence,
        start=start,
        shard=shard,
        initial_phi=initial_phi,
        p_start=p_start,
    )
    runner.warn_stacklevel = 4  # step -> _run -> simulate -> the user's call
    show = sys.stderr.isatty() if progress is None else bool(progress)
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_events, unit="event", desc="jaxcrack", dynamic_ncols=True)
    try:
        while not runner.finished:
            runner.step()
            if bar is not None:
                rec = runner.last_record
                r0 = _lane(rec, 0)
                bar.update(int(np.sum(rec.flipped[:1])))
                bar.set_postfix(progress_fields(r0, params), refresh=False)
    finally:
        if bar is not None:
            bar.close()
    return runner.results()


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


def make_result(
    lattice, params, gamma, columns, st, reason, snaps, onset_index, solver, gtol, versions
):
    """A :class:`SimulationResult` from the driver's per-event ``columns`` (see
    :data:`COLUMNS`) and a final state ``st``. Used by the driver and by
    :func:`jaxcrack.load_run`."""
    dp = float(params.dp)

    def col(name, dtype):
        return np.asarray(columns[name], dtype=dtype)

    events = Events(
        p=col("p_index", np.int64) * dp,
        p_index=col("p_index", np.int64),
        cell=col("cell", np.int64),
        dry=col("dry", np.int8),
        margin=col("margin", np.float64),
        iterations=col("iterations", np.int64),
        grad_evals=col("grad_evals", np.int64),
        grad_norm=col("grad_norm", np.float64),
        converged=col("converged", bool),
        p_steps=col("p_steps", np.int64),
        p_step_grad_evals=col("p_step_grad_evals", np.int64),
        p_steps_converged=col("p_steps_converged", bool),
    )
    obs = Observables(
        dry_fraction=col("dry_fraction", np.float64),
        X_max=col("X_max", np.float64),
        X_0=col("X_0", np.float64),
        X_1=col("X_1", np.float64),
    )
    return SimulationResult(
        lattice=lattice,
        params=params,
        gamma=np.asarray(gamma),
        events=events,
        observables=obs,
        phi=np.asarray(st.phi),
        u=np.asarray(st.u),
        p=float(st.p_index) * dp,
        p_index=int(st.p_index),
        stop_reason=reason,
        snapshots=snaps,
        onset_index=int(onset_index),
        solver=solver,
        gtol=float(gtol),
        versions=dict(versions),
    )


_DOC_ARGS = """
    Args:
      lattice: :class:`TriangularLattice`.
      gamma: drying resistances, see :func:`~jaxcrack.random_gamma`.
      params: concrete :class:`Params`.
      stop_depth: stop once ``X_max >= stop_depth`` (a fraction of H in ``(0, 1]``).
      stop_dry_fraction: stop once the dry fraction reaches this value.
      max_events: stop after this many flips.
      p_max: stop when p would exceed it. Default ``p_onset + 20 dgamma``, past which even a
        rigid lattice has dried every reachable cell.
      solver, gtol, maxiter: relaxation options, see :func:`~jaxcrack.relax`.
      snapshot_every: keep ``(u, phi, p)`` every this many events (the final state is always
        kept).
      on_nonconvergence: ``"warn"`` (default; recorded on the event and warned), ``"raise"``
        (:class:`NonConvergenceError`) or ``"stop"`` (end the run, stop_reason
        ``"nonconverged"``).
      progress: show a tqdm bar (default: when stderr is a terminal).
      start: ``"onset"`` (default) starts one grid step below the analytic onset of
        eq. (air invasion condition) from the exact uniaxial state; ``"zero"`` steps from
        ``p = 0``. Both give the same run.
      initial_phi: ``(M,)`` 0/1 mask of cells dry from the start, e.g. an initial crack
        (:func:`~jaxcrack.invasion.initial_crack`; paper, Sec. V C). Needs ``start="zero"``
        and an explicit ``p_max``; the hardness condition is then not enforced, since a dry
        region can grow where the first invasion cannot happen. Default: all wet.
      p_start: with ``initial_phi`` only: relax the undeformed lattice at this pressure
        (rounded down to the grid ``n dp``, as ``p_max`` is) and go on from there; default 0.
        With ``p_max`` equal to it the run stays at one pressure: it ends once no interface
        cell is unstable there.
"""


def simulate(
    lattice,
    gamma,
    params,
    *,
    stop_depth=None,
    stop_dry_fraction=None,
    max_events=None,
    p_max=None,
    solver="auto",
    gtol=DEFAULT_GTOL,
    maxiter=None,
    snapshot_every=None,
    on_nonconvergence="warn",
    progress=None,
    start="onset",
    initial_phi=None,
    p_start=None,
):
    """Run the drying invasion on one lattice until a stop condition holds.

    Returns a :class:`SimulationResult`.
    """
    require_x64()
    g = check_gamma(gamma, lattice) if isinstance(lattice, TriangularLattice) else gamma
    return _run(
        lattice,
        np.asarray(g)[None],
        params,
        batched=False,
        stop_depth=stop_depth,
        stop_dry_fraction=stop_dry_fraction,
        max_events=max_events,
        p_max=p_max,
        solver=solver,
        gtol=gtol,
        maxiter=maxiter,
        snapshot_every=snapshot_every,
        on_nonconvergence=on_nonconvergence,
        progress=progress,
        start=start,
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
    solver="auto",
    gtol=DEFAULT_GTOL,
    maxiter=None,
    snapshot_every=None,
    on_nonconvergence="warn",
    progress=None,
    start="onset",
    shard=None,
    initial_phi=None,
    p_start=None,
):
    """Run ``B`` lanes (one per row of ``gammas`` ``(B, M)``) in lockstep with ``jax.vmap``.

    All lanes share ``params`` and start at the earliest lane's onset. Each lane stops on its
    own condition. Returns a list of ``B`` :class:`SimulationResult`, each equal to the run
    :func:`simulate` gives for that gamma with the same ``start`` grid index.

    With several local devices (GPUs, or CPU devices forced by
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N``) the lanes are split over them with
    ``jax.shard_map`` over a one-axis mesh named ``"seeds"``; each device vmaps its block.
    ``shard=False`` keeps everything on one device; see :func:`seed_shards`.
    """
    require_x64()
    g = (
        check_gamma(gammas, lattice, batched=True)
        if isinstance(lattice, TriangularLattice)
        else gammas
    )
    return _run(
        lattice,
        np.asarray(g),
        params,
        batched=True,
        stop_depth=stop_depth,
        stop_dry_fraction=stop_dry_fraction,
        max_events=max_events,
        p_max=p_max,
        solver=solver,
        gtol=gtol,
        maxiter=maxiter,
        snapshot_every=snapshot_every,
        on_nonconvergence=on_nonconvergence,
        progress=progress,
        start=start,
        shard=shard,
        initial_phi=initial_phi,
        p_start=p_start,
    )


simulate.__doc__ += _DOC_ARGS
simulate_batch.__doc__ += _DOC_ARGS
