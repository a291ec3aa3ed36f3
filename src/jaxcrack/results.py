"""What a run returns: the event table, snapshots, the result of one lane, and resume points.

The fields of :class:`Events` are generated from the event schema
(:data:`jaxcrack.schema.EVENT_SCHEMA`), as are the observables kept per event.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import numpy as np

from .lattice import TriangularLattice
from .observables import Observables
from .params import Params
from .schema import COLUMNS, EVENT_SCHEMA, EVENTS_FIELDS

__all__ = [
    "Events",
    "Snapshot",
    "SimulationResult",
    "ResumePoint",
    "make_result",
    "versions",
]

Events = NamedTuple("Events", [(name, np.ndarray) for name in EVENTS_FIELDS])
Events.__doc__ = "Every flip of a run, as NumPy arrays of length ``n_events``.\n\n" + "\n".join(
    ["p: pressure of the flip (``p_index dp``)"]
    + [f"{c.name}: {c.doc}" for c in EVENT_SCHEMA if c.group == "event"]
)


class Snapshot(NamedTuple):
    """The state after ``event`` flips: u ``(N, 2)``, phi ``(M,)``, p."""

    event: int
    p: float
    p_index: int
    u: np.ndarray
    phi: np.ndarray


@dataclasses.dataclass
class SimulationResult:
    """Outcome of :func:`~jaxcrack.simulate` (one lane).

    events: :class:`Events`; observables: :class:`~jaxcrack.observables.Observables` of arrays,
    one entry per event (after the flip); phi, u, p, p_index: final state; stop_reason: one of
    :data:`~jaxcrack.schema.STOP_REASONS`; snapshots: list of :class:`Snapshot`; onset_index:
    grid index the run started from.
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


class ResumePoint(NamedTuple):
    """Everything a single-lane :class:`~jaxcrack.invasion.Runner` needs to continue a run
    after ``n`` events.

    state: :class:`~jaxcrack.step.InvasionState` of NumPy values (one lane) after
    ``n = state.n_events`` flips; columns: ``{name: (n,) array}`` for every name in
    :data:`~jaxcrack.schema.COLUMNS`; snapshots: the :class:`Snapshot` list kept so far (events
    ``<= n``); onset_index: the grid index the run started from (checked against the one
    recomputed from params and gamma); stop_override: ``None`` or a host-side stop reason
    (``"nonconverged"``).
    """

    state: object
    columns: dict
    snapshots: list
    onset_index: int
    stop_override: str | None = None


def versions() -> dict:
    """The versions a result was computed with (stored in results and run directories)."""
    import jaxlib

    from ._version import __version__

    return {
        "jaxcrack": __version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "x64": bool(jax.config.read("jax_enable_x64")),
        "backend": jax.default_backend(),
    }


def make_result(
    lattice, params, gamma, columns, st, reason, snaps, onset_index, solver, gtol, versions
):
    """A :class:`SimulationResult` from the driver's per-event ``columns`` (see
    :data:`~jaxcrack.schema.COLUMNS`) and a final state ``st``. Used by the driver and by
    :func:`jaxcrack.load_run`."""
    dp = float(params.dp)
    cols = {name: np.asarray(columns[name], dtype=dtype) for name, dtype in COLUMNS}
    events = Events(p=cols["p_index"] * dp, **{n: cols[n] for n in EVENTS_FIELDS if n != "p"})
    obs = Observables(**{n: cols[n] for n in Observables._fields})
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
