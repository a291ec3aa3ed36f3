"""The jitted event step: advance one lane (or a vmapped batch of lanes) to its next flip.

One call of :func:`advance`:

1. while no interface cell is unstable: raise ``p`` by one grid step ``dp`` and relax (P1);
   the warm start is the old state scaled by ``(p_new/p_old)^(1/nu)``, which is the exact
   relaxed state of the homogeneous energy at fixed phi, so these relaxations are short
   (``p_search="bisect"`` tries 1, 2, 4, ... steps ahead and bisects instead, see
   :func:`advance`);
2. flip the most unstable interface cell (:mod:`jaxcrack.flip_rule`) and relax again.

Both are passes of one ``while_loop`` around one relaxation call, so the solver is traced and
compiled once per step (about 30 % less compile time than two call sites), and the relaxed
states are bit for bit those of two separate loops.

Pressures live on the grid ``p_n = n dp``. The step is a pure function of an immutable
:class:`InvasionState`; ``phi`` is a float mask so nothing retraces as cells flip. The
relaxation options are a static :class:`~jaxcrack.options.RelaxOptions`. Batched lanes run in
lockstep; each stops on its own condition and then idles. With several local devices the lanes
are split over them (``jax.shard_map`` over a mesh axis ``"seeds"``), each device vmapping its
own block.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from . import analytic
from .contract import RelaxInfo, no_relaxation
from .flip_rule import most_unstable
from .mechanics import free_to_full, full_to_free, mechanical_energy
from .observables import Observables, observables
from .options import RelaxOptions
from .params import Params
from .relaxation import relax_free
from .schema import COLUMNS, STOP_CODES

_R = STOP_CODES

__all__ = [
    "InvasionState",
    "StepRecord",
    "Stops",
    "SEED_AXIS",
    "PassCarry",
    "P_SEARCH_GROWTH",
    "relax_state",
    "begin_passes",
    "passes_go_on",
    "pass_problem",
    "end_pass",
    "finish_event",
    "advance",
    "seed_mesh",
    "over_lanes",
    "compiled_advance",
    "compiled_relax",
    "compiled_start_check",
    "seed_shards",
    "initial_state",
]


class InvasionState(NamedTuple):
    """State of one lane between events (immutable pytree).

    u: ``(N, 2)`` relaxed displacements; phi: ``(M,)`` float 0/1; p_index: int, ``p = p_index dp``;
    n_events: flips so far; done: the lane has stopped; reason: index into
    :data:`~jaxcrack.schema.STOP_REASONS`.
    """

    u: jax.Array
    phi: jax.Array
    p_index: jax.Array
    n_events: jax.Array
    done: jax.Array
    reason: jax.Array


# What one call of advance did, per lane: whether it flipped and at which pressure, every
# column of the event schema, and the lane's status after the call.
StepRecord = NamedTuple(
    "StepRecord",
    [("flipped", jax.Array), ("p", jax.Array)]
    + [(name, jax.Array) for name, _ in COLUMNS]
    + [("finite", jax.Array), ("done", jax.Array), ("reason", jax.Array)],
)
StepRecord.__doc__ = (
    "What one call of :func:`advance` did (scalars per lane): ``flipped``, ``p``, every column "
    "of :data:`jaxcrack.schema.EVENT_SCHEMA`, then ``finite``, ``done`` and ``reason``."
)


class PassCarry(NamedTuple):
    """The carry of :func:`advance`'s loop of passes (scalars per lane, ``u`` ``(N, 2)``).

    (u_lo, k_lo): the last stable relaxed state and its grid index; hi: the lowest tried
    unstable grid index (-1: none yet), u_hi its state (after the flip pass: the relaxed
    flipped state) and (cell, margin) its flip candidate; step: the next trial offset from
    k_lo; any_u: hi is the first unstable index, so the next pass flips; info: the RelaxInfo
    of the flip pass; n, nge, conv: the count, gradient evaluations and convergence of the
    search relaxations.
    """

    u_lo: jax.Array
    k_lo: jax.Array
    u_hi: jax.Array
    hi: jax.Array
    step: jax.Array
    phi: jax.Array
    any_u: jax.Array
    cell: jax.Array
    margin: jax.Array
    flipped: jax.Array
    info: RelaxInfo
    n: jax.Array
    nge: jax.Array
    conv: jax.Array
    finite: jax.Array


class Stops(NamedTuple):
    """The traced stop conditions of a run (scalars shared by all lanes)."""

    stop_depth: jax.Array
    stop_dry_fraction: jax.Array
    p_max_index: jax.Array
    max_events: jax.Array


def relax_state(lattice, options: RelaxOptions, u, phi, p, params):
    """Relax the full displacements ``u`` ``(N, 2)`` at fixed ``phi`` and ``p``:
    ``(u, RelaxInfo)``."""
    x, info = relax_free(lattice, full_to_free(lattice, u), phi, p, params, options)
    return free_to_full(lattice, x), info


def _p_of(k, params):
    return k.astype(jnp.float64) * params.dp


# How far the pressure search of each p_search mode widens its trial step after a stable one.
P_SEARCH_GROWTH = {"step": 1, "bisect": 2}


def begin_passes(lattice, state: InvasionState, gamma, params: Params):
    """The carry before the first pass of an event from ``state``, and whether the state has
    a wet cell: ``(PassCarry, has_wet)``."""
    any0, cell0, margin0 = most_unstable(
        lattice, state.u, state.phi, _p_of(state.p_index, params), gamma
    )
    k0 = state.p_index
    c = PassCarry(
        u_lo=state.u,
        k_lo=k0,
        u_hi=state.u,
        hi=jnp.where(any0, k0, -1).astype(k0.dtype),
        step=jnp.ones((), k0.dtype),
        phi=state.phi,
        any_u=any0,
        cell=cell0,
        margin=margin0,
        flipped=jnp.array(False),
        info=no_relaxation(),
        n=jnp.array(0),
        nge=jnp.array(0, jnp.int64),
        conv=jnp.array(True),
        finite=jnp.array(True),
    )
    return c, jnp.any(state.phi < 0.5)


def passes_go_on(c: PassCarry, active, has_wet, stops: Stops):
    """Whether the event needs another pass (a search relaxation, or the flip)."""
    search = (c.hi >= 0) | (has_wet & (c.k_lo < stops.p_max_index))
    return active & ~c.flipped & c.finite & (c.any_u | search)


def pass_problem(c: PassCarry, params: Params, stops: Stops):
    """The relaxation of the next pass: ``(u0 (N, 2), phi (M,), p, j)``. A search pass
    (``~c.any_u``) relaxes at the tried grid index ``j`` from the last stable state scaled by
    ``(p_new/p_old)^(1/nu)``; the flip pass relaxes the flipped state at ``hi``."""
    searching = ~c.any_u
    j = jnp.where(c.hi >= 0, (c.k_lo + c.hi) // 2, jnp.minimum(c.k_lo + c.step, stops.p_max_index))
    p_old, p_new = _p_of(c.k_lo, params), _p_of(jnp.where(searching, j, c.hi), params)
    scale = jnp.where(p_old > 0, (p_new / jnp.where(p_old > 0, p_old, 1.0)) ** (1 / params.nu), 1.0)
    flipped_phi = c.phi.at[c.cell].set(1.0 - c.phi[c.cell])
    u0 = jnp.where(searching, c.u_lo * scale, c.u_hi)
    return u0, jnp.where(searching, c.phi, flipped_phi), p_new, j


def end_pass(lattice, c: PassCarry, u_new, info: RelaxInfo, p_new, j, gamma, growth: int):
    """The carry after a pass whose relaxation (:func:`pass_problem`) gave ``u_new``, ``info``."""
    searching = ~c.any_u
    flipped_phi = c.phi.at[c.cell].set(1.0 - c.phi[c.cell])
    unstable, cell_j, margin_j = most_unstable(lattice, u_new, c.phi, p_new, gamma)
    stable = searching & ~unstable
    found = searching & unstable
    k_lo = jnp.where(stable, j, c.k_lo)
    hi = jnp.where(found, j, c.hi)
    return PassCarry(
        u_lo=jnp.where(stable, u_new, c.u_lo),
        k_lo=k_lo,
        u_hi=jnp.where(found | c.any_u, u_new, c.u_hi),
        hi=hi,
        step=jnp.where(stable & (c.hi < 0), c.step * growth, c.step),
        phi=jnp.where(searching, c.phi, flipped_phi),
        any_u=c.any_u | (searching & (hi >= 0) & (hi == k_lo + 1)),
        cell=jnp.where(found, cell_j, c.cell),
        margin=jnp.where(found, margin_j, c.margin),
        flipped=c.any_u,
        info=jax.tree.map(lambda a, b: jnp.where(searching, b, a), info, c.info),
        n=c.n + searching.astype(c.n.dtype),
        nge=c.nge + jnp.where(searching, info.grad_evals, 0),
        conv=c.conv & (c.any_u | info.converged),
        finite=c.finite & jnp.all(jnp.isfinite(u_new)),
    )


def finish_event(lattice, state: InvasionState, c: PassCarry, gamma, params, stops, has_wet):
    """The lane's state and :class:`StepRecord` after its last pass (``c``) from ``state``."""
    active = ~state.done
    flip, phi, any_u, info, finite = c.flipped, c.phi, c.any_u, c.info, c.finite
    n_ps, nge_ps, conv_ps = c.n, c.nge, c.conv
    # After a flip: the relaxed flipped state at hi. Without one: the last stable state, and
    # the record names the candidate there, as it always has.
    u_new = jnp.where(flip, c.u_hi, c.u_lo)
    k = jnp.where(flip, c.hi, c.k_lo)
    _, cell_end, margin_end = most_unstable(lattice, u_new, phi, _p_of(k, params), gamma)
    cell = jnp.where(flip, c.cell, cell_end)
    margin = jnp.where(flip, c.margin, margin_end)
    p = _p_of(k, params)
    new_val = 1.0 - state.phi[cell]
    n_events = state.n_events + flip.astype(state.n_events.dtype)
    obs: Observables = observables(lattice, phi)

    reason = jnp.array(_R["running"])
    reason = jnp.where(active & has_wet & ~any_u & (k >= stops.p_max_index), _R["p_max"], reason)
    reason = jnp.where(flip & (n_events >= stops.max_events), _R["max_events"], reason)
    reason = jnp.where(
        flip & (obs.dry_fraction >= stops.stop_dry_fraction),
        _R["stop_dry_fraction"],
        reason,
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


def advance(
    lattice,
    options: RelaxOptions,
    state: InvasionState,
    gamma,
    params: Params,
    stops: Stops,
    p_search: str = "step",
):
    """Advance one lane to its next flip (pure; see the module docstring).

    ``p_search`` (static): ``"step"`` relaxes at every grid pressure up to the first unstable
    one; ``"bisect"`` tries the grid indices ``k + 1, k + 2, k + 4, ...`` from the last stable
    one and then bisects between the last stable and the first unstable tried index, relaxing
    only there (from the last stable state, scaled), so a gap of ``n`` grid steps costs about
    ``2 log2 n`` relaxations instead of ``n``. Both give the first unstable grid index when
    the set of unstable cells only grows with ``p`` at fixed ``phi`` (the margins ``s_m =
    p (1 + tr U_m) - gamma_m`` increase with ``p``, as they do while ``|tr U| << 1``);
    ``"bisect"`` cannot see an instability that appears and disappears again inside a gap.

    Returns ``(new_state, StepRecord)``. A lane that is already done is returned unchanged.
    """
    active = ~state.done
    growth = P_SEARCH_GROWTH[p_search]
    c0, has_wet = begin_passes(lattice, state, gamma, params)

    # One loop, one relaxation site: each pass either relaxes at a tried grid pressure (P2)
    # or flips the most unstable cell and relaxes (P3, the last pass), so the solver is traced
    # and compiled once per step, not twice. With growth 1 every pass tries k_lo + 1: plain
    # stepping, operation for operation.
    def body(c: PassCarry):
        u0, phi_r, p_new, j = pass_problem(c, params, stops)
        u_new, info = relax_state(lattice, options, u0, phi_r, p_new, params)
        return end_pass(lattice, c, u_new, info, p_new, j, gamma, growth)

    c = lax.while_loop(lambda c: passes_go_on(c, active, has_wet, stops), body, c0)
    return finish_event(lattice, state, c, gamma, params, stops, has_wet)


SEED_AXIS = "seeds"


def seed_mesh(n_shards: int):
    return jax.make_mesh((n_shards,), (SEED_AXIS,), devices=jax.local_devices()[:n_shards])


def over_lanes(f, batched: bool, n_shards: int):
    """vmap ``f(lane_a, lane_b, shared_c, shared_d)`` over its first two arguments, and with
    ``n_shards > 1`` split the lanes over that many local devices with ``shard_map``: each
    device vmaps its own block of lanes. Each block then runs its own while-loops, so a device
    whose lanes converge early does not wait inside the step for the others, and the
    host callbacks (the default SuperLU Newton direction) run on the host thread of each
    device."""
    if not batched:
        return jax.jit(f)
    f = jax.vmap(f, in_axes=(0, 0, None, None))
    if n_shards == 1:
        return jax.jit(f)
    P = jax.sharding.PartitionSpec
    mesh = seed_mesh(n_shards)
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


def compiled_advance(
    lattice, options: RelaxOptions, batched: bool, n_shards: int = 1, p_search: str = "step"
):
    """:func:`advance` compiled for one lattice, options and ``p_search``, vmapped if
    ``batched`` and split over ``n_shards`` devices (cached, so every Runner with these
    statics shares it)."""
    return _compiled_advance(lattice, options, bool(batched), int(n_shards), p_search)


@functools.cache
def _compiled_advance(lattice, options, batched, n_shards, p_search):
    step = functools.partial(advance, lattice, options, p_search=p_search)
    return over_lanes(step, batched, n_shards)


@functools.cache
def compiled_relax(lattice, options: RelaxOptions, batched: bool, n_shards: int = 1):
    """:func:`relax_state` compiled as :func:`compiled_advance` is."""

    def f(u, phi, p, params):
        return relax_state(lattice, options, u, phi, p, params)

    return over_lanes(f, batched, n_shards)


@functools.cache
def compiled_start_check(lattice):
    """``(u (B, N, 2), phi (B, M), p, params) -> (max over lanes of max|dJ~/du|, u with the
    clamped row set to 0)``, jitted: whether a start state is already an equilibrium."""

    def check(u, phi, p, params):
        def one(u, phi):
            x = full_to_free(lattice, u)
            g = jax.grad(
                lambda x: mechanical_energy(lattice, free_to_full(lattice, x), phi, p, params)
            )(x)
            return jnp.max(jnp.abs(g)), free_to_full(lattice, x)

        gn, u = jax.vmap(one)(u, phi)
        return jnp.max(gn), u

    return jax.jit(check)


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
