"""The teacher-forced model of an observed run: the replay and the predicted event pressures.

For a trial ``theta = (log K, log G[, log dgamma])``, :class:`ReplayModel` replays the
observed flips (relax after each, follow the branch to the next pressure, flip the observed
cell) and predicts every leading event's crossing pressure with its exact Jacobian
(:func:`jaxcrack.sensitivity.next_event_pressure` under ``jax.jacfwd``, vmapped over chunks of
events; the onset in closed form). The method is described in :mod:`jaxcrack.calibrate`, which
owns the fit; this module owns the compiled pieces and one evaluation of the residuals.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import analytic
from .flip_rule import most_unstable, unstable_cells
from .observation import event_kinds, leading_events
from .options import RelaxOptions
from .params import Params
from .sensitivity import next_event_pressure, onset_pressure
from .step import relax_state

__all__ = ["ModelSpec", "Evaluation", "ReplayModel"]

_SQRT12 = math.sqrt(12.0)


# --------------------------------------------------------------------------------------------
# The compiled pieces: one replay step, and the vmapped predictions with their Jacobian
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Everything that changes the traced code (the compile-cache key)."""

    lattice: object
    ropts: RelaxOptions
    nu: float
    b: float
    fit_dgamma: bool


def _params(st: ModelSpec, theta, data):
    """Params at theta. ``data = (gbase, (dgamma, dp))`` is traced, so observations of other dp
    or dgamma share the compiled code (neither enters the energy: dp is the observation's grid,
    dgamma Params' record of the disorder unless it is fitted)."""
    dg = jnp.exp(theta[2]) if st.fit_dgamma else data[1][0]
    return Params(jnp.exp(theta[0]), jnp.exp(theta[1]), dg, nu=st.nu, b=st.b, dp=data[1][1])


def _gamma(st: ModelSpec, theta, data):
    """gamma: the observed one, or ``1 + dgamma xi`` when dgamma is fitted (gbase = xi)."""
    gbase = data[0]
    return 1.0 + jnp.exp(theta[2]) * gbase if st.fit_dgamma else gbase


@functools.partial(jax.jit, static_argnums=0)
def _replay(st: ModelSpec, theta, u, phi, p_from, p_to, cell, data):
    """One observed flip: follow the branch from ``p_from`` to ``p_to`` at fixed ``phi``
    (scaled warm start, eq. g:homogenerous), check the observed cell, flip it, relax.

    Returns ``(u_after (N, 2), phi_after (M,), cell_unstable, most_unstable_cell, converged)``.
    """
    params, gamma = _params(st, theta, data), _gamma(st, theta, data)
    u, info_a = relax_state(
        st.lattice, st.ropts, u * (p_to / p_from) ** (1.0 / st.nu), phi, p_to, params
    )
    unstable, _ = unstable_cells(st.lattice, u, phi, p_to, gamma)
    _, pick, _ = most_unstable(st.lattice, u, phi, p_to, gamma)
    phi_new = phi.at[cell].set(1.0 - phi[cell])
    u_new, info_b = relax_state(st.lattice, st.ropts, u, phi_new, p_to, params)
    return u_new, phi_new, unstable[cell], pick, info_a.converged & info_b.converged


def _one_event(st: ModelSpec, theta, u, phi, p, data):
    ev = next_event_pressure(
        st.lattice,
        u,
        phi,
        p,
        _gamma(st, theta, data),
        _params(st, theta, data),
        solver=st.ropts.solver,
        gtol=st.ropts.gtol,
        maxiter=st.ropts.maxiter,
    )
    return ev.p, (ev.p, ev.cell, ev.immediate, ev.found, ev.converged)


def _onset_event(st: ModelSpec, top, theta, data):
    gmin = jnp.min(_gamma(st, theta, data)[top])
    p = onset_pressure(jnp.exp(theta[0]), jnp.exp(theta[1]), nu=st.nu, gamma_min=gmin)
    return p, p


@functools.partial(jax.jit, static_argnums=0)
def _events_jac(st: ModelSpec, theta, u, phi, p, data):
    """Predictions for a chunk of leading events, vmapped: ``p* (C,)``, the Jacobian
    ``(C, P)``, critical cell, immediate, found, converged."""

    def one(u, phi, p):
        jac, aux = jax.jacfwd(lambda t: _one_event(st, t, u, phi, p, data), has_aux=True)(theta)
        return (jac,) + aux

    jac, pstar, cell, immediate, found, conv = jax.vmap(one)(u, phi, p)
    return pstar, jac, cell, immediate, found, conv


@functools.partial(jax.jit, static_argnums=(0, 1))
def _onset_jac(st: ModelSpec, top: tuple, theta, data):
    jac, p = jax.jacfwd(lambda t: _onset_event(st, jnp.asarray(top), t, data), has_aux=True)(theta)
    return p, jac


# --------------------------------------------------------------------------------------------
# One evaluation: replay, predict, residuals
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Evaluation:
    """One evaluation of :class:`ReplayModel` at ``theta``."""

    theta: np.ndarray
    p_pred: np.ndarray
    r: np.ndarray  # (L,) residuals in units of sigma
    J: np.ndarray  # (L, P)
    valid: bool
    problem: str
    checks: dict


class ReplayModel:
    """The observation, the static options and the evaluation of ``(r, J)`` at a theta.

    r: ``(L,)`` residuals ``(p_pred - (p_obs - dp/2)) / sigma``, ``sigma = dp/sqrt(12)``, of
    the leading events; J: ``(L, P)`` their derivatives in theta.
    """

    def __init__(self, obs, fit_dgamma, ropts, chunk):
        self.obs = obs
        dgamma = obs.dgamma if obs.dgamma is not None else _spread(obs.gamma)
        self.st = ModelSpec(obs.lattice, ropts, obs.nu, obs.b, fit_dgamma)
        gbase = jnp.asarray(obs.xi if fit_dgamma else obs.gamma)
        self.data = (gbase, jnp.asarray([dgamma, obs.dp], jnp.float64))
        self.events = leading_events(obs)
        self.kinds = event_kinds(obs, self.events)
        self.sigma = obs.dp / _SQRT12
        self.p_obs = obs.p[self.events]
        self.p_mid = self.p_obs - 0.5 * obs.dp
        self.chunk = int(chunk)
        self.top = tuple(int(c) for c in np.flatnonzero(np.asarray(obs.lattice.top_cells)))
        self.evaluations = 0

    def evaluate(self, theta) -> Evaluation:
        self.evaluations += 1
        obs, st = self.obs, self.st
        theta_j = jnp.asarray(theta, jnp.float64)
        lat, p = obs.lattice, obs.p
        K, G = math.exp(theta[0]), math.exp(theta[1])
        u = analytic.uniaxial_displacement(lat, p[0], K, G, obs.nu)
        phi = jnp.asarray(obs.phi0)
        lead = set(int(k) for k in self.events if k >= 1)
        starts = {}
        n_unstable = n_pick = n_conv = 0
        p_from = p[0]
        for k in range(obs.n_events):
            if k in lead:
                starts[k] = (u, phi, p_from)
            u, phi, unstable, pick, conv = _replay(
                st, theta_j, u, phi, p_from, p[k], int(obs.cell[k]), self.data
            )
            n_unstable += bool(unstable)
            n_pick += int(pick) == int(obs.cell[k])
            n_conv += bool(conv)
            p_from = p[k]
        P = len(theta)
        pred = np.full(self.events.shape[0], np.nan)
        J = np.zeros((self.events.shape[0], P))
        crit = np.full(self.events.shape[0], -1)
        immediate = np.zeros(self.events.shape[0], bool)
        found = np.ones(self.events.shape[0], bool)
        ok = np.ones(self.events.shape[0], bool)
        rows = [i for i, k in enumerate(self.events) if k >= 1]
        if self.events.shape[0] and self.events[0] == 0:
            p0, j0 = _onset_jac(st, self.top, theta_j, self.data)
            pred[0], J[0] = float(p0), np.asarray(j0)
            crit[0] = int(obs.cell[0])
        for c0 in range(0, len(rows), self.chunk):
            idx = rows[c0 : c0 + self.chunk]
            pad = idx + [idx[-1]] * (self.chunk - len(idx))
            us = jnp.stack([starts[int(self.events[i])][0] for i in pad])
            phis = jnp.stack([starts[int(self.events[i])][1] for i in pad])
            ps = jnp.asarray([starts[int(self.events[i])][2] for i in pad])
            out = _events_jac(st, theta_j, us, phis, ps, self.data)
            pstar, jac, cell, imm, fnd, conv = (np.asarray(a)[: len(idx)] for a in out)
            pred[idx], J[idx], crit[idx] = pstar, jac, cell
            immediate[idx], found[idx], ok[idx] = imm, fnd, conv
        n_lead = self.events.shape[0]
        problem = ""
        if not np.all(found & np.isfinite(pred)):
            k = int(self.events[np.argmax(~(found & np.isfinite(pred)))])
            problem = f"no instability on the relaxed branch before event {k}"
        r = (pred - self.p_mid) / self.sigma
        J = J / self.sigma
        checks = {
            "avalanche_events": int(obs.n_events - n_lead),
            "observed_cell_unstable": int(n_unstable),
            "observed_cell_is_most_unstable": int(n_pick),
            "replay_relaxations_converged": int(n_conv),
            "critical_cell_matches": int(np.sum(crit == obs.cell[self.events])),
            "immediate_predictions": int(np.sum(immediate)),
            "predictions_converged": int(np.sum(ok)),
            "within_quantisation_interval": int(
                np.sum(np.abs(pred - self.p_mid) <= 0.5 * obs.dp * (1 + 1e-9))
            ),
        }
        return Evaluation(np.asarray(theta, float), pred, r, J, not problem, problem, checks)


def _spread(gamma) -> float:
    return float(min(max(0.5 * (np.max(gamma) - np.min(gamma)), 1e-12), 0.999))
