"""The per-event record of a run, described once.

:data:`EVENT_SCHEMA` is the single table of what a run keeps for every flip. Everything else is
generated from it: the fields of :class:`~jaxcrack.results.Events` (plus the derived pressure
``p = p_index dp``), the observables after each flip (:class:`~jaxcrack.observables.Observables`
fields), the columns the driver accumulates (:data:`COLUMNS`), the checkpoint arrays
``event_<name>`` (:func:`checkpoint_key`), and the columns of ``events.csv``
(:data:`CSV_COLUMNS`, :func:`csv_row`). The jitted step's
:class:`~jaxcrack.step.StepRecord` carries the same names.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "Column",
    "EVENT_SCHEMA",
    "EVENT_COLUMNS",
    "OBSERVABLE_COLUMNS",
    "COLUMNS",
    "EVENTS_FIELDS",
    "STOP_REASONS",
    "STOP_CODES",
    "CSV_COLUMNS",
    "checkpoint_key",
    "csv_row",
]


class Column(NamedTuple):
    """One per-event quantity: ``name``, NumPy ``dtype``, the ``group`` it belongs to
    (``"event"``: the flip and its relaxations; ``"observable"``: the dry region after it) and
    a one-line ``doc``."""

    name: str
    dtype: type
    group: str
    doc: str


EVENT_SCHEMA = (
    Column("p_index", np.int64, "event", "grid index of the flip's pressure, p = p_index dp"),
    Column("cell", np.int64, "event", "the flipped cell"),
    Column("dry", np.int8, "event", "its new state: 1 dry, 0 wet"),
    Column("margin", np.float64, "event", "s_m = p (1 + tr U_m) - gamma_m before the flip"),
    Column("iterations", np.int64, "event", "solver iterations of the relaxation after it"),
    Column("grad_evals", np.int64, "event", "gradient evaluations of that relaxation"),
    Column("grad_norm", np.float64, "event", "its final max_n |dJ~/du_n|"),
    Column("converged", np.bool_, "event", "that relaxation reached gtol"),
    Column("p_steps", np.int64, "event", "pressure steps before the flip"),
    Column("p_step_grad_evals", np.int64, "event", "gradient evaluations of those steps"),
    Column("p_steps_converged", np.bool_, "event", "every pressure-step relaxation converged"),
    Column("dry_fraction", np.float64, "observable", "dry cells / M after the flip"),
    Column("X_max", np.float64, "observable", "depth of the deepest dry centroid / H"),
    Column("X_0", np.float64, "observable", "area-weighted X_0 = <h>"),
    Column("X_1", np.float64, "observable", "area-weighted X_1 = <h^2>/2"),
)

# (name, dtype) pairs, as the driver, the checkpoints and the resume points use them.
EVENT_COLUMNS = tuple((c.name, c.dtype) for c in EVENT_SCHEMA if c.group == "event")
OBSERVABLE_COLUMNS = tuple((c.name, c.dtype) for c in EVENT_SCHEMA if c.group == "observable")
COLUMNS = EVENT_COLUMNS + OBSERVABLE_COLUMNS
# Events holds the pressure itself first, then the event group.
EVENTS_FIELDS = ("p",) + tuple(name for name, _ in EVENT_COLUMNS)

STOP_REASONS = (
    "running",
    "stop_depth",
    "stop_dry_fraction",
    "p_max",
    "max_events",
    "all_dry",
    "nonfinite",
    "nonconverged",
    # Host side only (jaxcrack.runloop): stopped by the user / ended by an error.
    "interrupted",
    "failed",
)
STOP_CODES = {name: k for k, name in enumerate(STOP_REASONS)}


def checkpoint_key(name: str) -> str:
    """The checkpoint array that holds the column ``name`` (``event_<name>``)."""
    return f"event_{name}"


# events.csv: the event index, p and (p-1)/dgamma, then every column of the schema.
CSV_COLUMNS = ("index", "p", "(p-1)/dgamma") + tuple(c.name for c in EVENT_SCHEMA)


def _csv_value(dtype, v):
    # repr of a float reads back exactly; bools as 0/1.
    if dtype is np.float64:
        return repr(float(v))
    if dtype is np.bool_:
        return int(bool(v))
    return int(v)


def csv_row(k: int, col, dp: float, dgamma: float) -> list:
    """The ``events.csv`` row of event ``k`` from ``col`` (a mapping with every column name)."""
    p = int(col["p_index"]) * dp
    return [k, repr(p), repr((p - 1.0) / dgamma)] + [
        _csv_value(c.dtype, col[c.name]) for c in EVENT_SCHEMA
    ]
