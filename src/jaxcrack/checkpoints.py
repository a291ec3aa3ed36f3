"""The files of one run in its run directory: checkpoints, snapshots and the ``events.csv`` log
(layout and manifest: :mod:`jaxcrack.rundir`).

A checkpoint ``checkpoints/ckpt-<n>.npz`` holds the full state after ``n`` events and the event
table so far (the arrays ``event_<name>`` of the event schema, :mod:`jaxcrack.schema`), a
snapshot ``snapshots/snap-<n>.npz`` the state ``(u, phi, p)`` after ``n`` events; both are
checksummed npz files written atomically (:mod:`jaxcrack.files`) and name the run they belong to
(its ``run_id`` and, for checkpoints, its fingerprint). ``events.csv`` has the columns
:data:`jaxcrack.schema.CSV_COLUMNS`, one line per flip.
"""

from __future__ import annotations

import csv
import io as _io
from pathlib import Path

import numpy as np

from .files import CheckpointError, atomic_write, npz_bytes, read_npz
from .options import STOP_OPTION_NAMES
from .schema import COLUMNS, CSV_COLUMNS, STOP_CODES, STOP_REASONS, checkpoint_key, csv_row

__all__ = [
    "FORMAT_VERSION",
    "CHECKPOINT_FORMAT",
    "SNAPSHOT_FORMAT",
    "CKPT_DIR",
    "SNAP_DIR",
    "list_checkpoints",
    "list_snapshots",
    "checkpoint_file",
    "read_checkpoint",
    "checkpoint_arrays",
    "resume_point_from",
    "reopened",
    "snapshot_file",
    "write_snapshot",
    "read_snapshot",
    "load_snapshots",
    "events_csv_bytes",
    "EventLog",
]

FORMAT_VERSION = 1  # of the run-directory format: the manifest and these files
CHECKPOINT_FORMAT = "jaxcrack-checkpoint"
SNAPSHOT_FORMAT = "jaxcrack-snapshot"
CKPT_DIR = "checkpoints"
SNAP_DIR = "snapshots"
_CKPT_PREFIX = "ckpt-"
_SNAP_PREFIX = "snap-"


# --------------------------------------------------------------------------------------------
# Checkpoints and snapshots
# --------------------------------------------------------------------------------------------


def _numbered(folder: Path, prefix: str) -> list[tuple[int, Path]]:
    out = []
    if folder.is_dir():
        for f in folder.iterdir():
            name = f.name
            if name.startswith(prefix) and name.endswith(".npz"):
                try:
                    out.append((int(name[len(prefix) : -4]), f))
                except ValueError:
                    continue
    return sorted(out)


def list_checkpoints(path) -> list[tuple[int, Path]]:
    """``[(n_events, file), ...]`` of the checkpoint files present, oldest first."""
    return _numbered(Path(path) / CKPT_DIR, _CKPT_PREFIX)


def list_snapshots(path) -> list[tuple[int, Path]]:
    """``[(event, file), ...]`` of the snapshot files present, oldest first."""
    return _numbered(Path(path) / SNAP_DIR, _SNAP_PREFIX)


def checkpoint_file(path: Path, n_events: int) -> Path:
    """``DIR/checkpoints/ckpt-<n>.npz``."""
    return Path(path) / CKPT_DIR / f"{_CKPT_PREFIX}{n_events:09d}.npz"


def read_checkpoint(file, manifest: dict | None = None) -> dict:
    """Arrays of a checkpoint file, verified (checksum; run id and fingerprint when
    ``manifest`` is given). Raises :class:`CheckpointError`."""
    arrays = read_npz(Path(file), "checkpoint")
    if str(arrays.get("format")) != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {file} has format {arrays.get('format')!r}")
    if manifest is not None:
        if str(arrays["run_id"]) != manifest["run_id"]:
            raise CheckpointError(f"checkpoint {file} belongs to another run (run_id differs)")
        if str(arrays["fingerprint"]) != manifest["fingerprint"]:
            raise CheckpointError(
                f"checkpoint {file} was written with different parameters (fingerprint differs)"
            )
    return arrays


def checkpoint_arrays(runner, manifest, wall_time_s) -> dict:
    """The arrays of a checkpoint of lane 0 of ``runner`` (a
    :class:`~jaxcrack.invasion.Runner`, or anything with its ``resume_point``, ``stop_reason``
    and ``dp``)."""
    rp = runner.resume_point(0)
    st = rp.state
    arrays = {
        "format": np.asarray(CHECKPOINT_FORMAT),
        "format_version": np.asarray(FORMAT_VERSION),
        "run_id": np.asarray(manifest["run_id"]),
        "fingerprint": np.asarray(manifest["fingerprint"]),
        "jaxcrack_version": np.asarray(manifest["versions"]["jaxcrack"]),
        "n_events": np.asarray(int(st.n_events), dtype=np.int64),
        "p_index": np.asarray(int(st.p_index), dtype=np.int64),
        "p": np.asarray(int(st.p_index) * runner.dp, dtype=np.float64),
        "done": np.asarray(bool(st.done)),
        "reason": np.asarray(int(st.reason), dtype=np.int64),
        "stop_reason": np.asarray(runner.stop_reason(0)),
        "stop_override": np.asarray(rp.stop_override or ""),
        "onset_index": np.asarray(rp.onset_index, dtype=np.int64),
        "u": np.asarray(st.u, dtype=np.float64),
        "phi": np.asarray(st.phi, dtype=np.float64),
        "snapshot_events": np.asarray([s.event for s in rp.snapshots], dtype=np.int64),
        "wall_time_s": np.asarray(float(wall_time_s)),
        checkpoint_key("p"): np.asarray(rp.columns["p_index"], dtype=np.int64) * runner.dp,
    }
    for name, dtype in COLUMNS:
        arrays[checkpoint_key(name)] = np.asarray(rp.columns[name], dtype=dtype)
    return arrays


def resume_point_from(arrays, snapshots):
    """The :class:`~jaxcrack.results.ResumePoint` stored in checkpoint ``arrays``, with the
    :class:`~jaxcrack.results.Snapshot` list ``snapshots``."""
    from .results import ResumePoint
    from .step import InvasionState

    n = int(arrays["n_events"])
    state = InvasionState(
        u=arrays["u"],
        phi=arrays["phi"],
        p_index=int(arrays["p_index"]),
        n_events=n,
        done=bool(arrays["done"]),
        reason=int(arrays["reason"]),
    )
    cols = {name: arrays[checkpoint_key(name)] for name, _ in COLUMNS}
    return ResumePoint(
        state=state,
        columns=cols,
        snapshots=snapshots,
        onset_index=int(arrays["onset_index"]),
        stop_override=str(arrays["stop_override"]) or None,
    )


def reopened(point, options, p_max_index: int, changed=()):
    """``point`` (a :class:`~jaxcrack.results.ResumePoint`) running again if it stopped on a
    stop condition (:data:`~jaxcrack.options.STOP_OPTION_NAMES`) that the run options
    ``options`` (a :class:`~jaxcrack.options.RunOptions`; ``p_max_index`` its grid index of
    ``p_max``) no longer meet at its state: the state after the stopping event (a flip,
    relaxed; for ``p_max`` the last stable state and its pressure) is the one from which a run
    with those stops goes on. A condition met there, as the step judges it
    (:func:`jaxcrack.step.finish_event`), keeps the run stopped; one of ``changed`` (the names
    just moved) met there is a ``ValueError``, since the run started with it would have ended
    earlier. Any other reason (all dry, a non-finite state) stands."""
    st = point.state
    reason = STOP_REASONS[int(st.reason)]
    if reason not in STOP_OPTION_NAMES:
        return point
    n = int(st.n_events)
    last = {k: float(point.columns[k][-1]) for k in ("dry_fraction", "X_max")} if n else {}
    met = {
        "max_events": options.max_events is not None and n >= options.max_events,
        "stop_dry_fraction": options.stop_dry_fraction is not None
        and last.get("dry_fraction", 0.0) >= options.stop_dry_fraction,
        "stop_depth": options.stop_depth is not None
        and last.get("X_max", 0.0) >= options.stop_depth,
        "p_max": reason == "p_max" and int(st.p_index) >= p_max_index,
    }
    early = [k for k in changed if met.get(k)]
    if early:
        raise ValueError(
            f"{early[0]} = {getattr(options, early[0])!r} is already met after event {n} "
            f"(dry fraction {last.get('dry_fraction', 0.0):.6g}, X_max "
            f"{last.get('X_max', 0.0):.6g}): a run cannot be shortened"
        )
    if any(met.values()):
        return point
    return point._replace(state=st._replace(done=False, reason=STOP_CODES["running"]))


def snapshot_file(path: Path, event: int) -> Path:
    """``DIR/snapshots/snap-<event>.npz``."""
    return Path(path) / SNAP_DIR / f"{_SNAP_PREFIX}{event:09d}.npz"


def write_snapshot(path: Path, manifest: dict, snap) -> Path:
    """Write the :class:`~jaxcrack.results.Snapshot` ``snap`` atomically; returns its file."""
    f = snapshot_file(path, snap.event)
    arrays = {
        "format": np.asarray(SNAPSHOT_FORMAT),
        "run_id": np.asarray(manifest["run_id"]),
        "event": np.asarray(snap.event, dtype=np.int64),
        "p": np.asarray(snap.p, dtype=np.float64),
        "p_index": np.asarray(snap.p_index, dtype=np.int64),
        "u": np.asarray(snap.u, dtype=np.float64),
        "phi": np.asarray(snap.phi, dtype=np.float64),
    }
    atomic_write(f, npz_bytes(arrays))
    return f


def read_snapshot(f: Path, manifest: dict):
    """The :class:`~jaxcrack.results.Snapshot` in file ``f``, verified (checksum, run id)."""
    from .results import Snapshot

    a = read_npz(f, "snapshot")
    if str(a["run_id"]) != manifest["run_id"]:
        raise CheckpointError(f"snapshot {f} belongs to another run (run_id differs)")
    return Snapshot(int(a["event"]), float(a["p"]), int(a["p_index"]), a["u"], a["phi"])


def load_snapshots(path, manifest, events, on_message=None) -> list:
    """The snapshots after ``events`` that verify; the others are reported and left out."""
    out = []
    for k in events:
        f = snapshot_file(path, int(k))
        try:
            out.append(read_snapshot(f, manifest))
        except (CheckpointError, OSError) as exc:
            if on_message is not None:
                on_message(f"snapshot after event {int(k)} is unusable and left out: {exc}")
    return out


# --------------------------------------------------------------------------------------------
# events.csv
# --------------------------------------------------------------------------------------------


def events_csv_bytes(columns: dict, dp: float, dgamma: float) -> bytes:
    """The whole ``events.csv`` of the event table ``columns`` (``{name: array}``)."""
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    n = len(columns["cell"])
    for k in range(n):
        w.writerow(csv_row(k, {c: columns[c][k] for c in columns}, dp, dgamma))
    return buf.getvalue().encode()


class EventLog:
    """Append-only events.csv; one flushed line per flip."""

    def __init__(self, path: Path, dp: float, dgamma: float):
        self.path = Path(path)
        self.fh = open(path, "a", newline="")
        self.w = csv.writer(self.fh, lineterminator="\n")
        self.dp, self.dgamma = dp, dgamma

    def append(self, ev):
        r = ev.record
        col = {name: getattr(r, name) for name in r._fields}
        try:
            self.w.writerow(csv_row(ev.index, col, self.dp, self.dgamma))
            self.fh.flush()
        except OSError as exc:  # name the file (a full disk says only "No space left")
            raise OSError(exc.errno, exc.strerror, str(self.path)) from exc

    def close(self):
        try:
            self.fh.close()
        except OSError:  # the unflushed tail of a failed write; resume rewrites the log
            pass
