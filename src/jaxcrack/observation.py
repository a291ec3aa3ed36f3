"""An observed run as data for the inverse problem: the lattice, gamma, and the flip sequence.

:class:`Observation` is what :mod:`jaxcrack.calibrate` fits: which cell flipped, to which
state, at which grid pressure ``p_index dp``, starting from a known mask ``phi0``. Nothing of
the mechanics is kept: the relaxed states depend on the unknown ``K`` and ``G`` and are
recomputed for every trial value.

Three sources give one (all validated the same way, before anything is compiled):

- :func:`from_result`: a :class:`~jaxcrack.SimulationResult` (``phi0`` is recovered by
  undoing the flips from the final mask);
- :func:`load`: a run directory written by jaxcrack (``run.json``, through
  :func:`jaxcrack.load_run`), or one written by hand in the format below;
- :func:`observe`: plain arrays.

**Hand-written run directory** (docs/calibration.md): ``observation.json`` with ``{"lattice":
{"nx": .., "ny": ..}, "dp": .., "nu": 2.0, "b": 1e4, "dgamma": ..}`` (``nu``, ``b`` and
``dgamma`` optional; ``dgamma`` is needed only to fit it), ``gamma.npy`` (or the file named by
``"gamma_file"``; ``.npy``, ``.npz`` or text), and ``events.csv`` (or ``"events_file"``) with
the columns ``cell``, ``dry`` (the cell's new state, 1 dry / 0 wet) and ``p_index`` (or ``p``,
which must lie on the grid ``n dp``), one row per flip in the order they happened; the other
columns of a jaxcrack ``events.csv`` are ignored. An optional ``"initial_phi_file"`` gives the
starting mask (all wet by default).

**What an event says.** Pressures are raised on the grid ``p_n = n dp`` until some interface
cell is unstable, and every unstable cell then flips at that pressure, one after another (an
avalanche). The first flip at a new grid pressure (a *leading* event) brackets the continuous
crossing pressure of the relaxed branch in ``(p_n - dp, p_n]``; a later flip at the same
pressure (an *avalanche* event) says only that the cell was unstable there.
"""

from __future__ import annotations

import csv
import functools
import json
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from ._checks import check_positive, check_range, require_x64
from .disorder import check_gamma
from .flip_rule import interface_masks
from .lattice import TriangularLattice
from .params import DEFAULT_B

__all__ = [
    "Observation",
    "observe",
    "from_result",
    "load",
    "leading_events",
    "event_kinds",
    "OBSERVATION_FILE",
]

OBSERVATION_FILE = "observation.json"


class Observation(NamedTuple):
    """A validated observed run (build it with :func:`observe`, :func:`from_result` or
    :func:`load`).

    lattice: the lattice; gamma: ``(M,)`` drying resistances; dp: grid step of ``p``; nu, b:
    the model's exponent and smoothing constant; dgamma: the disorder half-width if known
    (``None`` otherwise), so that ``xi = (gamma - 1)/dgamma`` is the normalised disorder;
    phi0: ``(M,)`` 0/1 mask before the first flip; cell, dry, p_index: ``(n,)`` the flipped
    cells, their new states (1 dry) and grid pressures ``p = p_index dp`` (non-decreasing).
    """

    lattice: TriangularLattice
    gamma: np.ndarray
    dp: float
    nu: float
    b: float
    dgamma: float | None
    phi0: np.ndarray
    cell: np.ndarray
    dry: np.ndarray
    p_index: np.ndarray

    @property
    def n_events(self) -> int:
        return int(self.cell.shape[0])

    @property
    def p(self) -> np.ndarray:
        """``(n,)`` the event pressures ``p_index dp``."""
        return self.p_index * self.dp

    @property
    def xi(self) -> np.ndarray:
        """``(M,)`` normalised disorder ``(gamma - 1)/dgamma`` (needs ``dgamma``)."""
        if self.dgamma is None:
            raise ValueError("the observation has no dgamma, so its normalised disorder is unknown")
        return (self.gamma - 1.0) / self.dgamma

    def head(self, n: int) -> Observation:
        """The first ``n`` events only (``1 <= n <= n_events``)."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n:
            raise ValueError(f"n_events must be an integer >= 1, got {n!r}")
        n = min(int(n), self.n_events)
        return self._replace(cell=self.cell[:n], dry=self.dry[:n], p_index=self.p_index[:n])


@functools.partial(jax.jit, static_argnums=0)
def _masks(lattice, phi):
    return interface_masks(lattice, phi)


def _int_array(name, x) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {arr.shape}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise ValueError(f"{name} must hold integers")
        arr = arr.astype(np.int64)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{name} must hold integers, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def observe(
    lattice: TriangularLattice,
    gamma,
    cell,
    dry,
    p_index,
    dp,
    *,
    phi0=None,
    nu: float = 2.0,
    b: float = DEFAULT_B,
    dgamma: float | None = None,
) -> Observation:
    """An :class:`Observation` from arrays, validated.

    Raises ``ValueError`` naming the problem: shapes, a cell index out of range, a state that
    is not 0/1, pressures that decrease, and above all an event that the model cannot have
    made -- a flipped cell that was not on the wet/dry interface of the state before it, or
    that already was in its new state.
    """
    require_x64()
    if not isinstance(lattice, TriangularLattice):
        raise ValueError(f"lattice must be a TriangularLattice, got {type(lattice).__name__}")
    M = lattice.num_cells
    gamma = check_gamma(gamma, lattice)
    check_positive("dp", dp)
    check_range("nu", nu, 1.0, float("inf"))
    check_positive("b", b)
    if dgamma is not None:
        check_range("dgamma", dgamma, 0.0, 1.0)
    cell, dry, p_index = (
        _int_array(k, v) for k, v in (("cell", cell), ("dry", dry), ("p_index", p_index))
    )
    n = cell.shape[0]
    if n == 0:
        raise ValueError("the observation holds no event")
    if dry.shape[0] != n or p_index.shape[0] != n:
        raise ValueError(
            f"cell, dry and p_index must have the same length, got {n}, {dry.shape[0]}, "
            f"{p_index.shape[0]}"
        )
    if np.any((cell < 0) | (cell >= M)):
        k = int(np.argmax((cell < 0) | (cell >= M)))
        raise ValueError(f"event {k}: cell {cell[k]} is out of range [0, {M})")
    if np.any((dry != 0) & (dry != 1)):
        raise ValueError("dry must be 0 (wet) or 1 (dry) for every event")
    if np.any(p_index < 1):
        raise ValueError("p_index must be >= 1 (pressures p = p_index dp > 0)")
    if np.any(np.diff(p_index) < 0):
        k = int(np.argmax(np.diff(p_index) < 0)) + 1
        raise ValueError(
            f"event {k}: p_index {p_index[k]} is below that of event {k - 1} "
            f"({p_index[k - 1]}); the pressure of a drying run never decreases"
        )
    if phi0 is None:
        phi0 = np.zeros(M)
    phi0 = np.asarray(phi0, dtype=np.float64)
    if phi0.shape != (M,) or np.any((phi0 != 0) & (phi0 != 1)):
        raise ValueError(f"phi0 must be a 0/1 array of shape ({M},)")
    phi = phi0.copy()
    for k in range(n):
        c = int(cell[k])
        if phi[c] == dry[k]:
            state = "dry" if dry[k] else "wet"
            raise ValueError(f"event {k}: cell {c} is already {state} before it flips to {state}")
        wet_if, dry_if = (np.asarray(m) for m in _masks(lattice, phi))
        if not (wet_if[c] if dry[k] else dry_if[c]):
            side = "wet" if dry[k] else "dry"
            raise ValueError(
                f"event {k}: cell {c} is not on the {side} side of the wet/dry interface of the "
                "state before it (a wet cell dries only next to a dry cell or the top surface, a "
                "dry cell re-wets only next to a wet cell); the events are inconsistent with this "
                "lattice or with the starting mask"
            )
        phi[c] = float(dry[k])
    return Observation(
        lattice=lattice,
        gamma=gamma,
        dp=float(dp),
        nu=float(nu),
        b=float(b),
        dgamma=None if dgamma is None else float(dgamma),
        phi0=phi0,
        cell=cell,
        dry=dry.astype(np.int8),
        p_index=p_index,
    )


def from_result(result) -> Observation:
    """The :class:`Observation` of a :class:`~jaxcrack.SimulationResult` (or of
    :func:`jaxcrack.load_run`'s result): its flips, gamma and parameters; ``phi0`` is the final
    mask with every flip undone."""
    ev = result.events
    phi0 = np.array(result.phi, dtype=np.float64)
    for c, d in zip(ev.cell[::-1], ev.dry[::-1], strict=True):
        phi0[int(c)] = 1.0 - float(d)
    prm = result.params
    return observe(
        result.lattice,
        result.gamma,
        ev.cell,
        ev.dry,
        ev.p_index,
        float(prm.dp),
        phi0=phi0,
        nu=prm.nu,
        b=prm.b,
        dgamma=float(prm.dgamma),
    )


def _read_events_csv(f: Path, dp: float):
    try:
        with f.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ValueError(f"{f} cannot be read: {exc}") from exc
    if not rows:
        raise ValueError(f"{f} holds no event")
    cols = set(rows[0])
    missing = {"cell", "dry"} - cols
    if missing or not ({"p_index", "p"} & cols):
        raise ValueError(
            f"{f} needs the columns cell, dry and p_index (or p); it has {sorted(cols)}"
        )
    try:
        cell = np.array([float(r["cell"]) for r in rows])
        dry = np.array([float(r["dry"]) for r in rows])
        if "p_index" in cols:
            p_index = np.array([float(r["p_index"]) for r in rows])
        else:
            n = np.array([float(r["p"]) for r in rows]) / dp
            if np.any(np.abs(n - np.round(n)) > 1e-6):
                k = int(np.argmax(np.abs(n - np.round(n)) > 1e-6))
                raise ValueError(f"{f}, row {k + 1}: p is not on the grid n dp (dp = {dp:g})")
            p_index = np.round(n)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{f}: a row is incomplete ({exc})") from None
    except ValueError as exc:
        if "grid" in str(exc):
            raise
        raise ValueError(f"{f}: a value is not a number ({exc})") from None
    return cell, dry, p_index


def load(path) -> Observation:
    """The :class:`Observation` in the run directory ``path``: a jaxcrack run (``run.json``; an
    unfinished run gives the events so far) or a hand-written ``observation.json`` directory
    (format in the module docstring)."""
    from .rundir import MANIFEST, load_gamma_file, load_run

    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"run directory {path} does not exist")
    if (path / MANIFEST).is_file():
        return from_result(load_run(path))
    f = path / OBSERVATION_FILE
    if not f.is_file():
        raise ValueError(
            f"{path} holds neither a jaxcrack run ({MANIFEST}) nor an {OBSERVATION_FILE} "
            "(the hand-written format of docs/calibration.md)"
        )
    try:
        meta = json.loads(f.read_text())
        lat = meta["lattice"]
        lattice = TriangularLattice(int(lat["nx"]), int(lat["ny"]))
        dp = float(meta["dp"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(
            f"{f} must be JSON with lattice.nx, lattice.ny and dp ({type(exc).__name__}: {exc})"
        ) from None
    check_positive("dp", dp)
    gamma = load_gamma_file(path / meta.get("gamma_file", "gamma.npy"), lattice)
    cell, dry, p_index = _read_events_csv(path / meta.get("events_file", "events.csv"), dp)
    phi0 = None
    if meta.get("initial_phi_file"):
        phi0 = np.load(path / meta["initial_phi_file"], allow_pickle=False)
    return observe(
        lattice,
        gamma,
        cell,
        dry,
        p_index,
        dp,
        phi0=phi0,
        nu=float(meta.get("nu", 2.0)),
        b=float(meta.get("b", DEFAULT_B)),
        dgamma=meta.get("dgamma"),
    )


def leading_events(obs: Observation) -> np.ndarray:
    """Indices of the leading events: the first flip at each new grid pressure. Event 0 is one
    only when the run starts all wet (then its pressure is the onset, a closed form of K + G);
    after an initial crack the state before it is not known."""
    k = np.flatnonzero(np.diff(obs.p_index) > 0) + 1
    if not np.any(obs.phi0 > 0.5):
        k = np.concatenate([[0], k])
    return k.astype(np.int64)


def event_kinds(obs: Observation, events) -> list[str]:
    """``"onset"`` (event 0 of an all-wet start), ``"drying"`` (a wet cell dries) or
    ``"rewetting"`` per event index."""
    fresh = not np.any(obs.phi0 > 0.5)
    return [
        "onset" if (k == 0 and fresh) else ("drying" if obs.dry[k] else "rewetting")
        for k in np.asarray(events)
    ]
