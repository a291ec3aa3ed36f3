"""Run directories: crash-safe checkpoints, resume, and :func:`load_run`.

A run directory holds one run of :func:`jaxcrack.simulate` in files that NumPy and the
standard library read (no jaxcrack needed)::

    DIR/run.json                       manifest: parameters, options, versions, status
    DIR/gamma.npy                      (M,) float64 drying resistances
    DIR/events.csv                     one line per flip, for people and `tail -f`
    DIR/checkpoints/ckpt-<n>.npz       full state after n events + the event table
    DIR/snapshots/snap-<n>.npz         (u, phi, p) after n events
    DIR/figures/                       written by `jaxcrack plot`

``<n>`` is the event count written with nine digits. The format is documented in the README
("Command line and result files").

**Crash safety.** Every file except ``events.csv`` is written whole into a temporary file in the
same folder (``.NAME.tmp-PID``), flushed and fsynced, then renamed over its final name with
:func:`os.replace` (atomic on POSIX file systems), and the folder is fsynced. A reader therefore
sees either the previous complete file or the new complete file, never a torn one, whatever
moment the process is killed. The two newest checkpoints are kept, and each one carries a
SHA-256 over its arrays (see :func:`array_checksum`), so a checkpoint damaged later (a truncated
copy, a bad disk) is detected and the previous one is used. ``events.csv`` is an append-only
log; on resume it is rewritten from the checkpoint, so lines written after the checkpoint are
dropped. Nothing is ever updated in place (the failure mode of HDF5 files killed mid-write).

**Resume.** :func:`resume_dir` picks the newest checkpoint that verifies, removes what was
written after it (snapshots, log lines, temporary files), and continues with
:class:`jaxcrack.invasion.Runner`. On one machine and backend the continued run is bitwise the
uninterrupted one: the state is saved exactly (float64 arrays) and the same compiled step runs
on it.

For tests, the environment variable ``_JAXCRACK_CRASH_TEST=STAGE:K`` makes the process kill
itself with SIGKILL at the ``K``-th checkpoint write, ``STAGE`` being ``write`` (half of the
temporary file written), ``rename`` (temporary file complete, not renamed) or ``after`` (renamed,
old checkpoints and run.json not yet updated).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import hashlib
import io as _io
import json
import math
import os
import signal
import time
import uuid
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RunDirError",
    "CheckpointError",
    "RunFailed",
    "RunOutcome",
    "Callbacks",
    "array_checksum",
    "read_manifest",
    "read_checkpoint",
    "list_checkpoints",
    "latest_checkpoint",
    "simulate_to_dir",
    "resume_dir",
    "load_run",
    "save_run",
    "run_summary",
    "check_expected",
    "load_gamma_file",
    "RUN_OPTIONS",
]

FORMAT = "jaxcrack-run"
FORMAT_VERSION = 1
CHECKPOINT_FORMAT = "jaxcrack-checkpoint"
SNAPSHOT_FORMAT = "jaxcrack-snapshot"
MANIFEST = "run.json"
GAMMA_FILE = "gamma.npy"
EVENTS_CSV = "events.csv"
CKPT_DIR = "checkpoints"
SNAP_DIR = "snapshots"
_CKPT_PREFIX = "ckpt-"
_SNAP_PREFIX = "snap-"

# Options of simulate() that define a run (they enter its fingerprint); all JSON scalars.
RUN_OPTIONS = (
    "stop_depth",
    "stop_dry_fraction",
    "max_events",
    "p_max",
    "solver",
    "gtol",
    "maxiter",
    "snapshot_every",
    "on_nonconvergence",
    "start",
)
PARAM_KEYS = ("K", "G", "dgamma", "nu", "b", "dp")


class RunDirError(ValueError):
    """A run directory cannot be used as asked (missing, another run, different parameters,
    another major version of jaxcrack, ...). The message says why."""


class CheckpointError(RuntimeError):
    """A checkpoint or snapshot file is truncated, corrupted or belongs to another run."""


class RunFailed(RuntimeError):
    """The run stopped on an error; ``event`` is the index of the event it failed at."""

    def __init__(self, message, event: int, cause: BaseException | None = None):
        super().__init__(message)
        self.event = event
        self.cause = cause


@dataclasses.dataclass
class RunOutcome:
    """What :func:`simulate_to_dir` and :func:`resume_dir` did.

    result: :class:`~jaxcrack.SimulationResult` of the state reached; status: ``"finished"``,
    ``"interrupted"`` (stopped by ``should_stop``, checkpoint written) or ``"failed"``
    (``error`` says which event and why; the last good state is checkpointed); path: the run
    directory; resumed_from: event count of the checkpoint a resume started from (``None`` for a
    new run).
    """

    result: object
    status: str
    path: Path
    error: str | None = None
    resumed_from: int | None = None
    failed_event: int | None = None


@dataclasses.dataclass
class Callbacks:
    """Optional hooks of the run loop (all take keyword-free positional arguments).

    on_start(runner, manifest); on_event(new_event, runner) after every flip;
    on_snapshot(snapshot, path); on_checkpoint(n_events, path); on_message(text) for notices
    (a corrupt checkpoint skipped, files truncated on resume).
    """

    on_start: Callable | None = None
    on_event: Callable | None = None
    on_snapshot: Callable | None = None
    on_checkpoint: Callable | None = None
    on_message: Callable | None = None

    def call(self, name, *args):
        f = getattr(self, name)
        if f is not None:
            f(*args)


# --------------------------------------------------------------------------------------------
# Low-level: checksums and atomic files
# --------------------------------------------------------------------------------------------


def array_checksum(arrays: dict) -> str:
    """SHA-256 (hex) over ``arrays`` except the key ``"checksum"``.

    For each name in sorted order: the UTF-8 name, the dtype string (``a.dtype.str``), the
    shape as ``repr(tuple)``, then the C-order bytes. This is the recipe to verify a file
    without jaxcrack::

        z = np.load(path); h = hashlib.sha256()
        for k in sorted(set(z.files) - {"checksum"}):
            a = np.ascontiguousarray(z[k])
            for part in (k.encode(), a.dtype.str.encode(), repr(a.shape).encode(), a.tobytes()):
                h.update(part)
        assert h.hexdigest() == str(z["checksum"])
    """
    h = hashlib.sha256()
    for k in sorted(set(arrays) - {"checksum"}):
        a = np.ascontiguousarray(arrays[k])
        for part in (k.encode(), a.dtype.str.encode(), repr(a.shape).encode(), a.tobytes()):
            h.update(part)
    return h.hexdigest()


def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


class _CrashTest:
    """Test hook: SIGKILL this process at the K-th checkpoint write (see module docstring)."""

    def __init__(self):
        spec = os.environ.get("_JAXCRACK_CRASH_TEST", "")
        self.stage, self.at = None, None
        if spec:
            stage, _, k = spec.partition(":")
            self.stage, self.at = stage, int(k or 1)
        self.count = 0

    def next_checkpoint(self):
        self.count += 1

    def maybe(self, stage):
        if self.stage == stage and self.count == self.at:
            os.kill(os.getpid(), signal.SIGKILL)


_crash = _CrashTest()


def _atomic_write(path: Path, data: bytes, *, crash: bool = False) -> None:
    """Write ``data`` to ``path``: temp file in the same folder, fsync, rename, fsync folder."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        if crash and _crash.stage == "write" and _crash.count == _crash.at:
            fh.write(data[: len(data) // 2])
            fh.flush()
            os.fsync(fh.fileno())
            _crash.maybe("write")
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    if crash:
        _crash.maybe("rename")
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _npz_bytes(arrays: dict) -> bytes:
    arrays = dict(arrays)
    arrays["checksum"] = np.asarray(array_checksum(arrays))
    buf = _io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _read_npz(path: Path, kind: str) -> dict:
    """Load every array of a checksummed npz, or raise :class:`CheckpointError`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise CheckpointError(
            f"{kind} {path} cannot be read ({type(exc).__name__}: {exc})"
        ) from exc
    if "checksum" not in arrays:
        raise CheckpointError(f"{kind} {path} has no checksum")
    if array_checksum(arrays) != str(arrays["checksum"]):
        raise CheckpointError(f"{kind} {path} fails its SHA-256 checksum (corrupted)")
    return arrays


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _major(version: str) -> str:
    return str(version).split(".")[0]


# --------------------------------------------------------------------------------------------
# Manifest
# --------------------------------------------------------------------------------------------


def _params_dict(params) -> dict:
    return {k: float(getattr(params, k)) for k in PARAM_KEYS}


def _fingerprint(lattice_d: dict, params_d: dict, gamma_sha: str, options: dict) -> str:
    blob = json.dumps(
        {"lattice": lattice_d, "params": params_d, "gamma_sha256": gamma_sha, "options": options},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def read_manifest(path) -> dict:
    """``run.json`` of a run directory as a dict; :class:`RunDirError` if it is not one."""
    path = Path(path)
    f = path / MANIFEST
    if not f.is_file():
        raise RunDirError(f"{path} is not a jaxcrack run directory (no {MANIFEST})")
    try:
        m = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise RunDirError(f"{f} cannot be read: {exc}") from exc
    if m.get("format") != FORMAT:
        raise RunDirError(f"{f} is not a jaxcrack run manifest (format {m.get('format')!r})")
    if int(m.get("format_version", 0)) > FORMAT_VERSION:
        raise RunDirError(
            f"{path} uses run-directory format version {m['format_version']}; this jaxcrack "
            f"reads up to version {FORMAT_VERSION}. Upgrade jaxcrack."
        )
    return m


def _write_manifest(path: Path, manifest: dict) -> None:
    manifest["updated"] = _now()
    _atomic_write(path / MANIFEST, _json_bytes(manifest))


def _check_major_version(path: Path, manifest: dict, action: str) -> None:
    from . import __version__

    theirs = manifest.get("versions", {}).get("jaxcrack", "?")
    if _major(theirs) != _major(__version__):
        raise RunDirError(
            f"refusing to {action} {path}: it was written by jaxcrack {theirs}, this is jaxcrack "
            f"{__version__} (different major version); use jaxcrack {_major(theirs)}.x"
        )


def _lattice_from(manifest):
    from .lattice import TriangularLattice

    lat = manifest["lattice"]
    return TriangularLattice(int(lat["nx"]), int(lat["ny"]))


def _params_from(manifest):
    from .params import Params

    p = manifest["params"]
    return Params(p["K"], p["G"], p["dgamma"], nu=p["nu"], b=p["b"], dp=p["dp"])


def _load_gamma(path: Path, manifest: dict) -> np.ndarray:
    f = path / GAMMA_FILE
    try:
        data = f.read_bytes()
    except OSError as exc:
        raise RunDirError(f"{f} cannot be read: {exc}") from exc
    want = manifest["gamma"]["sha256"]
    if _sha256_bytes(data) != want:
        raise RunDirError(f"{f} does not match the SHA-256 recorded in {MANIFEST} (corrupted?)")
    return np.load(_io.BytesIO(data), allow_pickle=False)


def _diff(a: dict, b: dict) -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            out.append(f"{k}: {a.get(k)!r} in the run directory, {b.get(k)!r} given")
    return out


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


def read_checkpoint(file, manifest: dict | None = None) -> dict:
    """Arrays of a checkpoint file, verified (checksum; run id and fingerprint when
    ``manifest`` is given). Raises :class:`CheckpointError`."""
    arrays = _read_npz(Path(file), "checkpoint")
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


def latest_checkpoint(path, manifest=None, *, on_message=None):
    """``(n_events, file, arrays)`` of the newest checkpoint that verifies, or ``None``.

    Newer files that fail verification are reported through ``on_message`` and skipped.
    """
    path = Path(path)
    manifest = read_manifest(path) if manifest is None else manifest
    for n, f in reversed(list_checkpoints(path)):
        try:
            return n, f, read_checkpoint(f, manifest)
        except CheckpointError as exc:
            if on_message is not None:
                on_message(f"skipping checkpoint: {exc}")
    return None


def _checkpoint_arrays(runner, manifest, wall_time_s) -> dict:
    from .invasion import COLUMNS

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
        "event_p": np.asarray(rp.columns["p_index"], dtype=np.int64) * runner.dp,
    }
    for name, dtype in COLUMNS:
        arrays[f"event_{name}"] = np.asarray(rp.columns[name], dtype=dtype)
    return arrays


def _resume_point_from(arrays, snapshots):
    from .invasion import COLUMNS, InvasionState, ResumePoint

    n = int(arrays["n_events"])
    state = InvasionState(
        u=arrays["u"],
        phi=arrays["phi"],
        p_index=int(arrays["p_index"]),
        n_events=n,
        done=bool(arrays["done"]),
        reason=int(arrays["reason"]),
    )
    cols = {name: arrays[f"event_{name}"] for name, _ in COLUMNS}
    return ResumePoint(
        state=state,
        columns=cols,
        snapshots=snapshots,
        onset_index=int(arrays["onset_index"]),
        stop_override=str(arrays["stop_override"]) or None,
    )


def _snapshot_file(path: Path, event: int) -> Path:
    return path / SNAP_DIR / f"{_SNAP_PREFIX}{event:09d}.npz"


def _write_snapshot(path: Path, manifest: dict, snap) -> Path:
    f = _snapshot_file(path, snap.event)
    arrays = {
        "format": np.asarray(SNAPSHOT_FORMAT),
        "run_id": np.asarray(manifest["run_id"]),
        "event": np.asarray(snap.event, dtype=np.int64),
        "p": np.asarray(snap.p, dtype=np.float64),
        "p_index": np.asarray(snap.p_index, dtype=np.int64),
        "u": np.asarray(snap.u, dtype=np.float64),
        "phi": np.asarray(snap.phi, dtype=np.float64),
    }
    _atomic_write(f, _npz_bytes(arrays))
    return f


def _read_snapshot(f: Path, manifest: dict):
    from .invasion import Snapshot

    a = _read_npz(f, "snapshot")
    if str(a["run_id"]) != manifest["run_id"]:
        raise CheckpointError(f"snapshot {f} belongs to another run (run_id differs)")
    return Snapshot(int(a["event"]), float(a["p"]), int(a["p_index"]), a["u"], a["phi"])


def _load_snapshots(path, manifest, events, on_message=None) -> list:
    out = []
    for k in events:
        f = _snapshot_file(path, int(k))
        try:
            out.append(_read_snapshot(f, manifest))
        except (CheckpointError, OSError) as exc:
            if on_message is not None:
                on_message(f"snapshot after event {int(k)} is unusable and left out: {exc}")
    return out


# --------------------------------------------------------------------------------------------
# events.csv
# --------------------------------------------------------------------------------------------

CSV_COLUMNS = (
    "index",
    "p",
    "(p-1)/dgamma",
    "p_index",
    "cell",
    "dry",
    "margin",
    "iterations",
    "grad_evals",
    "grad_norm",
    "converged",
    "p_steps",
    "p_step_grad_evals",
    "p_steps_converged",
    "dry_fraction",
    "X_max",
    "X_0",
    "X_1",
)


def _csv_row(k, col, dp, dgamma):
    p = int(col["p_index"]) * dp
    return [
        k,
        repr(p),
        repr((p - 1.0) / dgamma),
        int(col["p_index"]),
        int(col["cell"]),
        int(col["dry"]),
        repr(float(col["margin"])),
        int(col["iterations"]),
        int(col["grad_evals"]),
        repr(float(col["grad_norm"])),
        int(bool(col["converged"])),
        int(col["p_steps"]),
        int(col["p_step_grad_evals"]),
        int(bool(col["p_steps_converged"])),
        repr(float(col["dry_fraction"])),
        repr(float(col["X_max"])),
        repr(float(col["X_0"])),
        repr(float(col["X_1"])),
    ]


def _csv_bytes(columns: dict, dp: float, dgamma: float) -> bytes:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    n = len(columns["cell"])
    for k in range(n):
        w.writerow(_csv_row(k, {c: columns[c][k] for c in columns}, dp, dgamma))
    return buf.getvalue().encode()


class _EventLog:
    """Append-only events.csv; one flushed line per flip."""

    def __init__(self, path: Path, dp: float, dgamma: float):
        self.fh = open(path, "a", newline="")
        self.w = csv.writer(self.fh, lineterminator="\n")
        self.dp, self.dgamma = dp, dgamma

    def append(self, ev):
        r = ev.record
        col = {name: getattr(r, name) for name in r._fields}
        self.w.writerow(_csv_row(ev.index, col, self.dp, self.dgamma))
        self.fh.flush()

    def close(self):
        self.fh.close()


# --------------------------------------------------------------------------------------------
# Running into a directory
# --------------------------------------------------------------------------------------------


def load_gamma_file(file, lattice) -> np.ndarray:
    """gamma from a ``.npy``, ``.npz`` (array ``gamma`` or its only array) or text file
    (``np.loadtxt``), validated for ``lattice``."""
    from .disorder import check_gamma

    file = Path(file)
    if not file.is_file():
        raise ValueError(f"gamma_file {file} does not exist")
    try:
        if file.suffix == ".npy":
            g = np.load(file, allow_pickle=False)
        elif file.suffix == ".npz":
            with np.load(file, allow_pickle=False) as z:
                key = "gamma" if "gamma" in z.files else (z.files[0] if len(z.files) == 1 else None)
                if key is None:
                    raise ValueError(f"gamma_file {file} holds {z.files}; name the array 'gamma'")
                g = z[key]
        else:
            g = np.loadtxt(file, dtype=np.float64).ravel()
    except ValueError:
        raise
    except Exception as exc:
        raise ValueError(f"gamma_file {file} cannot be read: {exc}") from exc
    return check_gamma(g, lattice)


def _check_cadence(checkpoint_every, checkpoint_seconds, keep_checkpoints):
    if checkpoint_every is not None and (
        isinstance(checkpoint_every, bool)
        or not isinstance(checkpoint_every, (int, np.integer))
        or checkpoint_every < 1
    ):
        raise ValueError(f"checkpoint_every must be an integer >= 1, got {checkpoint_every!r}")
    if checkpoint_seconds is not None and not (
        isinstance(checkpoint_seconds, (int, float))
        and not isinstance(checkpoint_seconds, bool)
        and checkpoint_seconds > 0
        and math.isfinite(checkpoint_seconds)
    ):
        raise ValueError(f"checkpoint_seconds must be > 0, got {checkpoint_seconds!r}")
    if (
        isinstance(keep_checkpoints, bool)
        or not isinstance(keep_checkpoints, (int, np.integer))
        or keep_checkpoints < 2
    ):
        raise ValueError(f"keep_checkpoints must be an integer >= 2, got {keep_checkpoints!r}")


def _new_manifest(lattice, params, gamma, gamma_source, options, cadence, versions):
    gamma_bytes = _gamma_npy_bytes(gamma)
    lattice_d = {"nx": int(lattice.nx), "ny": int(lattice.ny)}
    params_d = _params_dict(params)
    gsha = _sha256_bytes(gamma_bytes)
    m = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "run_id": uuid.uuid4().hex,
        "created": _now(),
        "updated": _now(),
        "lattice": lattice_d,
        "params": params_d,
        "gamma": {"file": GAMMA_FILE, "sha256": gsha, "source": gamma_source},
        "options": options,
        "checkpointing": cadence,
        "fingerprint": _fingerprint(lattice_d, params_d, gsha, options),
        "versions": versions,
        "sessions": [],
        "status": "running",
        "stop_reason": "running",
        "error": None,
        "n_events": 0,
        "latest_checkpoint": None,
        "onset_index": None,
        "p_max_index": None,
        "wall_time_s": 0.0,
    }
    return m, gamma_bytes


def _gamma_npy_bytes(gamma) -> bytes:
    buf = _io.BytesIO()
    np.save(buf, np.asarray(gamma, dtype=np.float64), allow_pickle=False)
    return buf.getvalue()


def _options_dict(kw) -> dict:
    out = {}
    for k in RUN_OPTIONS:
        v = kw.get(k)
        if isinstance(v, (np.integer,)):
            v = int(v)
        elif isinstance(v, (np.floating,)):
            v = float(v)
        out[k] = v
    return out


def _prepare_dir(path: Path, fingerprint_args, overwrite: bool) -> None:
    """Refuse a directory that already holds a run (clearly), unless ``overwrite``."""
    if (path / MANIFEST).exists():
        try:
            m = read_manifest(path)
        except RunDirError:
            m = None
        if overwrite:
            return
        if m is None:
            raise RunDirError(f"{path} holds an unreadable {MANIFEST}; choose another --out")
        lattice_d, params_d, gsha, options = fingerprint_args
        diffs = _diff(
            {**m["lattice"], **m["params"], "gamma_sha256": m["gamma"]["sha256"], **m["options"]},
            {**lattice_d, **params_d, "gamma_sha256": gsha, **options},
        )
        if diffs:
            raise RunDirError(
                f"refusing to write into {path}: it holds another run with different "
                "parameters (" + "; ".join(diffs) + "). Choose another output directory."
            )
        raise RunDirError(
            f"{path} already holds this run ({m.get('n_events', 0)} events, status "
            f"{m.get('status')}); continue it with `jaxcrack resume {path}` or pass --overwrite"
        )
    if path.exists() and not path.is_dir():
        raise RunDirError(f"output path {path} exists and is not a directory")


def _remove_run_files(path: Path) -> None:
    for sub in (CKPT_DIR, SNAP_DIR):
        d = path / sub
        if d.is_dir():
            for f in d.iterdir():
                if f.is_file():
                    f.unlink()
    for name in (MANIFEST, GAMMA_FILE, EVENTS_CSV):
        f = path / name
        if f.exists():
            f.unlink()


def simulate_to_dir(
    path,
    lattice,
    gamma,
    params,
    *,
    gamma_source=None,
    stop_depth=None,
    stop_dry_fraction=None,
    max_events=None,
    p_max=None,
    solver="auto",
    gtol=None,
    maxiter=None,
    snapshot_every=None,
    on_nonconvergence="warn",
    start="onset",
    checkpoint_every=50,
    checkpoint_seconds=60.0,
    keep_checkpoints=2,
    overwrite=False,
    label: str | None = None,
    should_stop: Callable[[], bool] | None = None,
    callbacks: Callbacks | None = None,
) -> RunOutcome:
    """Run :func:`jaxcrack.simulate` with its results and checkpoints in the directory ``path``.

    The simulation options are those of :func:`jaxcrack.simulate`. A checkpoint is written
    after the initial relaxation, every ``checkpoint_every`` events or ``checkpoint_seconds``
    seconds (whichever comes first), when ``should_stop()`` turns true (checked at every event
    boundary; the run then ends as ``"interrupted"``), on a failure (the last good state) and at
    the end. The newest ``keep_checkpoints`` (>= 2) checkpoints are kept. ``label`` is stored
    in the manifest (``jaxcrack demo`` marks its own directories with it). ``gamma_source``
    (JSON) records where gamma came from, e.g. ``{"seed": 0}``.

    Invalid input raises ``ValueError`` (a :class:`RunDirError` for the directory) before
    anything is written. Returns a :class:`RunOutcome`.
    """
    from .disorder import check_gamma
    from .invasion import Runner, _versions
    from .lattice import TriangularLattice
    from .relax import DEFAULT_GTOL

    gtol = DEFAULT_GTOL if gtol is None else gtol
    path = Path(path)
    _check_cadence(checkpoint_every, checkpoint_seconds, keep_checkpoints)
    kw = dict(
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
    )
    options = _options_dict(kw)
    versions = _versions()
    cadence = {
        "every_events": checkpoint_every,
        "every_seconds": checkpoint_seconds,
        "keep": keep_checkpoints,
    }
    if isinstance(lattice, TriangularLattice):
        gamma = check_gamma(gamma, lattice)
        manifest, gamma_bytes = _new_manifest(
            lattice, params, gamma, gamma_source, options, cadence, versions
        )
        # Refuse an occupied directory before the (slow) start relaxation.
        _prepare_dir(
            path,
            (manifest["lattice"], manifest["params"], manifest["gamma"]["sha256"], options),
            overwrite,
        )
    # Validates every input (ValueError) and relaxes the start state.
    runner = Runner(lattice, gamma, params, **kw)
    path.mkdir(parents=True, exist_ok=True)
    lock = _DirLock(path)
    if overwrite:
        _remove_run_files(path)
    (path / CKPT_DIR).mkdir(exist_ok=True)
    (path / SNAP_DIR).mkdir(exist_ok=True)
    manifest["label"] = label
    manifest["onset_index"] = runner.onset_index
    manifest["p_max_index"] = runner.p_max_index
    _atomic_write(path / GAMMA_FILE, gamma_bytes)
    empty = runner.resume_point().columns
    _atomic_write(path / EVENTS_CSV, _csv_bytes(empty, runner.dp, float(params.dgamma)))
    manifest["sessions"].append({"started": _now(), "from_event": 0, "versions": versions})
    _write_manifest(path, manifest)
    with lock:
        return _drive(
            path, manifest, runner, should_stop, callbacks or Callbacks(), resumed_from=None
        )


def resume_dir(
    path,
    *,
    expect: dict | None = None,
    checkpoint_every=None,
    checkpoint_seconds=None,
    should_stop: Callable[[], bool] | None = None,
    callbacks: Callbacks | None = None,
) -> RunOutcome:
    """Continue the run in ``path`` from its newest valid checkpoint.

    ``expect`` may hold lattice sizes (``nx``, ``ny``), parameters (``K``, ``G``, ...) and run
    options (see :data:`RUN_OPTIONS`) that the caller means to resume with; any that differ
    from the run directory's make this raise :class:`RunDirError`, as do a different major
    version of jaxcrack, a manifest or gamma file that does not match its checksums, and
    checkpoints written with other parameters. ``checkpoint_every`` / ``checkpoint_seconds``
    change the cadence from now on. Returns a :class:`RunOutcome`.
    """

    path = Path(path)
    cb = callbacks or Callbacks()
    manifest = read_manifest(path)
    _check_major_version(path, manifest, "resume")
    if manifest.get("resumable") is False:
        raise RunDirError(f"{path} was written by save_run and holds no run options to resume")
    lattice_d, params_d = manifest["lattice"], manifest["params"]
    options = manifest["options"]
    check_expected(path, manifest, expect)
    gamma = _load_gamma(path, manifest)
    fp = _fingerprint(lattice_d, params_d, manifest["gamma"]["sha256"], options)
    if fp != manifest["fingerprint"]:
        raise RunDirError(
            f"refusing to resume {path}: the parameters in {MANIFEST} do not match the "
            "fingerprint the run was started with (the manifest was edited?)"
        )
    lattice = _lattice_from(manifest)
    params = _params_from(manifest)
    if gamma.shape != (lattice.num_cells,):
        raise RunDirError(
            f"refusing to resume {path}: gamma has shape {gamma.shape}, the lattice "
            f"{lattice.nx}x{lattice.ny} needs ({lattice.num_cells},)"
        )
    cad = dict(manifest.get("checkpointing", {}))
    if checkpoint_every is not None or checkpoint_seconds is not None:
        _check_cadence(
            checkpoint_every or cad.get("every_events"),
            checkpoint_seconds or cad.get("every_seconds"),
            int(cad.get("keep", 2)),
        )
        if checkpoint_every is not None:
            cad["every_events"] = checkpoint_every
        if checkpoint_seconds is not None:
            cad["every_seconds"] = checkpoint_seconds
        manifest["checkpointing"] = cad

    lock = _DirLock(path)
    with lock:
        return _resume_locked(path, manifest, lattice, params, gamma, options, should_stop, cb)


def _resume_locked(path, manifest, lattice, params, gamma, options, should_stop, cb):
    from .invasion import Runner, _versions

    # Pick the newest checkpoint that verifies; quarantine the broken newer ones.
    (path / CKPT_DIR).mkdir(exist_ok=True)
    (path / SNAP_DIR).mkdir(exist_ok=True)
    found = None
    for n, f in reversed(list_checkpoints(path)):
        try:
            found = (n, f, read_checkpoint(f, manifest))
            break
        except CheckpointError as exc:
            bad = f.with_name(f.name + ".corrupt")
            os.replace(f, bad)
            cb.call("on_message", f"{exc}; moved to {bad.name}, using an older checkpoint")
    _remove_temp_files(path)
    if found is None:
        cb.call("on_message", "no valid checkpoint: starting the run again from the beginning")
        n0 = 0
        runner = Runner(lattice, gamma, params, **options)
        snaps_keep = []
    else:
        n0, f, arrays = found
        snaps_keep = [int(k) for k in arrays["snapshot_events"]]
        snapshots = _load_snapshots(path, manifest, snaps_keep, cb.on_message)
        point = _resume_point_from(arrays, snapshots)
        runner = Runner(lattice, gamma, params, **options, resume=point)
        cb.call("on_message", f"resuming from {CKPT_DIR}/{f.name} (after event {n0})")
        if runner.onset_index != manifest.get("onset_index", runner.onset_index):
            raise RunDirError(f"refusing to resume {path}: onset index differs from the manifest")
    # Truncate whatever was written after the checkpoint.
    dropped = [f for k, f in _numbered(path / SNAP_DIR, _SNAP_PREFIX) if k not in snaps_keep]
    for f in dropped:
        f.unlink()
    cols = runner.resume_point().columns
    _atomic_write(path / EVENTS_CSV, _csv_bytes(cols, runner.dp, float(params.dgamma)))
    if dropped:
        cb.call("on_message", f"removed {len(dropped)} snapshot file(s) written after event {n0}")
    manifest["onset_index"] = runner.onset_index
    manifest["p_max_index"] = runner.p_max_index
    manifest["status"] = "running"
    manifest["error"] = None
    manifest["n_events"] = n0
    if found is not None:
        manifest["wall_time_s"] = float(found[2]["wall_time_s"])
        manifest["latest_checkpoint"] = f"{CKPT_DIR}/{found[1].name}"
    else:
        manifest["wall_time_s"] = 0.0
        manifest["latest_checkpoint"] = None
    versions = _versions()
    manifest["sessions"].append({"started": _now(), "from_event": n0, "versions": versions})
    if versions.get("jax") != manifest["versions"].get("jax") or versions.get(
        "backend"
    ) != manifest["versions"].get("backend"):
        cb.call(
            "on_message",
            "warning: jax version or backend differs from the run's start "
            f"({manifest['versions'].get('jax')}/{manifest['versions'].get('backend')} -> "
            f"{versions.get('jax')}/{versions.get('backend')}); the continuation may differ in "
            "the last bits",
        )
    _write_manifest(path, manifest)
    return _drive(path, manifest, runner, should_stop, cb, resumed_from=n0)


def check_expected(path, manifest: dict, expect: dict | None) -> None:
    """Raise :class:`RunDirError` naming every setting in ``expect`` (lattice sizes,
    parameters, run options; ``None`` values ignored) that differs from the run's."""
    if not expect:
        return
    given = {k: v for k, v in expect.items() if v is not None}
    have = {**manifest["lattice"], **manifest["params"], **manifest["options"]}
    unknown = sorted(set(given) - set(have))
    if unknown:
        raise RunDirError(f"unknown run settings {unknown}")
    diffs = _diff({k: have[k] for k in given}, given)
    if diffs:
        raise RunDirError(
            f"refusing to resume {path} with different settings (" + "; ".join(diffs) + ")"
        )


class _DirLock:
    """An exclusive ``flock`` on ``DIR/.lock`` for the life of a run, so that two processes
    never write one run directory. The kernel drops it when the process dies (even by SIGKILL).
    Where ``fcntl`` is missing (Windows) it does nothing."""

    def __init__(self, path: Path):
        self.fh = None
        try:
            import fcntl
        except ImportError:  # pragma: no cover
            return
        fh = open(path / ".lock", "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            who = fh.read().strip() or "?"
            fh.close()
            raise RunDirError(
                f"{path} is in use by another jaxcrack process (pid {who}); wait for it to end"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        self.fh = fh

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.fh is not None:
            self.fh.close()
            self.fh = None


def _remove_temp_files(path: Path) -> None:
    for d in (path, path / CKPT_DIR, path / SNAP_DIR):
        if d.is_dir():
            for f in d.iterdir():
                if f.name.startswith(".") and ".tmp-" in f.name:
                    f.unlink()


def _write_checkpoint(path, manifest, runner, wall_time_s, cb) -> Path:
    _crash.next_checkpoint()
    n = runner.n_events(0)
    f = path / CKPT_DIR / f"{_CKPT_PREFIX}{n:09d}.npz"
    _atomic_write(f, _npz_bytes(_checkpoint_arrays(runner, manifest, wall_time_s)), crash=True)
    _crash.maybe("after")
    keep = int(manifest.get("checkpointing", {}).get("keep", 2))
    ckpts = list_checkpoints(path)
    for _, old in ckpts[: max(0, len(ckpts) - keep)]:
        if old != f:
            old.unlink()
    manifest["n_events"] = n
    manifest["latest_checkpoint"] = f"{CKPT_DIR}/{f.name}"
    manifest["wall_time_s"] = float(wall_time_s)
    _write_manifest(path, manifest)
    cb.call("on_checkpoint", n, f)
    return f


def _drive(path, manifest, runner, should_stop, cb, *, resumed_from) -> RunOutcome:
    cad = manifest.get("checkpointing", {})
    every = cad.get("every_events")
    every_s = cad.get("every_seconds")
    wall0 = float(manifest.get("wall_time_s", 0.0))
    t0 = time.monotonic()

    def wall():
        return wall0 + time.monotonic() - t0

    cb.call("on_start", runner, manifest)
    log = _EventLog(path / EVENTS_CSV, runner.dp, float(runner.params.dgamma))
    status, error, failed_event = "finished", None, None
    try:
        last_n = runner.n_events(0)
        if resumed_from is None or runner.n_events(0) == 0:
            _write_checkpoint(path, manifest, runner, wall(), cb)
        last_t = time.monotonic()
        while not runner.finished:
            if should_stop is not None and should_stop():
                status = "interrupted"
                break
            k = runner.n_events(0)
            try:
                new = runner.step()
            except Exception as exc:  # any failure: record it, keep the last good state
                status, error, failed_event = "failed", f"{type(exc).__name__}: {exc}", k
                break
            for ev in new:
                log.append(ev)
                cb.call("on_event", ev, runner)
                if ev.snapshot is not None:
                    sf = _write_snapshot(path, manifest, ev.snapshot)
                    cb.call("on_snapshot", ev.snapshot, sf)
                if not _converged_rec(ev.record):
                    manifest["n_nonconverged"] = int(manifest.get("n_nonconverged", 0)) + 1
            n = runner.n_events(0)
            due_n = every is not None and n - last_n >= every
            due_t = every_s is not None and time.monotonic() - last_t >= every_s
            if (due_n or due_t) and not runner.finished:
                _write_checkpoint(path, manifest, runner, wall(), cb)
                last_n, last_t = n, time.monotonic()
        if status == "finished" and runner.stop_reason(0) == "nonconverged":
            k = runner.n_events(0) - 1
            status, failed_event = "failed", k
            error = (
                f"relaxation did not converge at event {k} and on_nonconvergence='stop' "
                "ended the run"
            )
        if status == "finished":
            final = runner.snapshot(0)
            snaps = runner.snapshots[0]
            if not snaps or snaps[-1].event != final.event:
                sf = _write_snapshot(path, manifest, final)
                cb.call("on_snapshot", final, sf)
        manifest["status"] = status
        manifest["error"] = error
        manifest["failed_event"] = failed_event
        reason = runner.stop_reason(0)
        if status == "interrupted":
            reason = "interrupted"
        elif status == "failed" and reason == "running":
            reason = "failed"
        manifest["stop_reason"] = reason
        _write_checkpoint(path, manifest, runner, wall(), cb)
    finally:
        log.close()
    result = runner.results(interrupted=status == "interrupted")[0]
    result.versions = dict(manifest["versions"])
    if status == "failed":
        result.stop_reason = manifest["stop_reason"]
    return RunOutcome(
        result=result,
        status=status,
        path=path,
        error=error,
        resumed_from=resumed_from,
        failed_event=failed_event,
    )


def _converged_rec(r) -> bool:
    return bool(r.converged and r.p_steps_converged)


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def load_run(path, *, on_message=None):
    """The :class:`~jaxcrack.SimulationResult` stored in the run directory ``path``.

    It is the result :func:`jaxcrack.simulate` returned (or would return) for the state of the
    newest valid checkpoint: for a finished run, equal to the uninterrupted simulate call
    (events, observables, final state, snapshots); for an unfinished one, the state so far with
    stop reason ``"interrupted"``, ``"failed"`` or ``"running"`` (a run still going or killed).
    Raises :class:`RunDirError` when ``path`` holds no usable run.
    """
    from .invasion import make_result

    path = Path(path)
    manifest = read_manifest(path)
    found = latest_checkpoint(path, manifest, on_message=on_message)
    if found is None:
        raise RunDirError(f"{path} holds no valid checkpoint yet")
    n, f, arrays = found
    lattice = _lattice_from(manifest)
    params = _params_from(manifest)
    gamma = _load_gamma(path, manifest)
    snaps = _load_snapshots(path, manifest, [int(k) for k in arrays["snapshot_events"]], on_message)
    point = _resume_point_from(arrays, snaps)
    reason = str(arrays["stop_reason"])
    if reason == "running" and manifest.get("status") in ("interrupted", "failed"):
        reason = manifest["status"]
    if not snaps or snaps[-1].event != n:
        from .invasion import Snapshot

        p_index = int(arrays["p_index"])
        final = Snapshot(n, p_index * float(params.dp), p_index, arrays["u"], arrays["phi"])
        snaps = snaps + [final]
    opts = manifest.get("options", {})
    from .relax import DEFAULT_GTOL

    return make_result(
        lattice,
        params,
        gamma,
        point.columns,
        point.state,
        reason,
        snaps,
        point.onset_index,
        opts.get("solver") or "auto",
        opts.get("gtol") or DEFAULT_GTOL,
        manifest.get("versions", {}),
    )


def save_run(result, path, *, overwrite: bool = False) -> Path:
    """Write a finished :class:`~jaxcrack.SimulationResult` (from simulate or simulate_batch)
    as a run directory that :func:`load_run` reads back. Such a directory cannot be resumed
    (the stop options of the run are not part of the result)."""
    from .invasion import COLUMNS, STOP_REASONS, InvasionState, ResumePoint

    path = Path(path)
    if (path / MANIFEST).exists() and not overwrite:
        raise RunDirError(f"{path} already holds a run; pass overwrite=True to replace it")
    if overwrite:
        _remove_run_files(path)
    options = {k: None for k in RUN_OPTIONS}
    options.update(solver=result.solver, gtol=float(result.gtol))
    manifest, gamma_bytes = _new_manifest(
        result.lattice, result.params, result.gamma, None, options, {"keep": 2}, result.versions
    )
    manifest["resumable"] = False
    manifest["onset_index"] = int(result.onset_index)
    path.mkdir(parents=True, exist_ok=True)
    (path / CKPT_DIR).mkdir(exist_ok=True)
    (path / SNAP_DIR).mkdir(exist_ok=True)
    _atomic_write(path / GAMMA_FILE, gamma_bytes)
    ev, obs = result.events, result.observables
    cols = {
        name: np.asarray(getattr(ev if name in ev._fields else obs, name), dtype=dtype)
        for name, dtype in COLUMNS
    }
    dp, dgamma = float(result.params.dp), float(result.params.dgamma)
    _atomic_write(path / EVENTS_CSV, _csv_bytes(cols, dp, dgamma))
    snaps = list(result.snapshots)
    final_in_list = bool(snaps) and snaps[-1].event == result.n_events
    keep = snaps[:-1] if final_in_list else snaps
    for s in snaps:
        _write_snapshot(path, manifest, s)

    reason = STOP_REASONS.index(result.stop_reason) if result.stop_reason in STOP_REASONS else 0
    state = InvasionState(result.u, result.phi, result.p_index, result.n_events, True, reason)
    point = ResumePoint(state, cols, keep, result.onset_index, None)

    class _Saved:  # the part of the Runner interface _checkpoint_arrays reads
        def resume_point(self, lane=0):
            return point

        def stop_reason(self, lane=0):
            return result.stop_reason

    _Saved.dp = dp
    arrays = _checkpoint_arrays(_Saved(), manifest, 0.0)
    f = path / CKPT_DIR / f"{_CKPT_PREFIX}{result.n_events:09d}.npz"
    _atomic_write(f, _npz_bytes(arrays))
    manifest.update(
        status="finished",
        stop_reason=result.stop_reason,
        n_events=result.n_events,
        latest_checkpoint=f"{CKPT_DIR}/{f.name}",
    )
    _write_manifest(path, manifest)
    return path


def run_summary(path) -> dict:
    """What ``jaxcrack info`` prints, as a dict: manifest fields, the checkpoints and whether
    they verify, the snapshots, and the last checkpointed state (p, (p-1)/dgamma, dry
    fraction, X_max, X_0, stop reason)."""
    path = Path(path)
    m = read_manifest(path)
    ckpts = []
    last = None
    for n, f in reversed(list_checkpoints(path)):
        try:
            a = read_checkpoint(f, m)
            ok, why = True, None
        except CheckpointError as exc:
            a, ok, why = None, False, str(exc)
        ckpts.append({"file": f"{CKPT_DIR}/{f.name}", "n_events": n, "valid": ok, "error": why})
        if ok and last is None:
            last = a
    state = None
    if last is not None:
        n = int(last["n_events"])
        dg = float(m["params"]["dgamma"])
        state = {
            "n_events": n,
            "p": float(last["p"]),
            "p_index": int(last["p_index"]),
            "(p-1)/dgamma": (float(last["p"]) - 1.0) / dg,
            "dry_fraction": float(last["event_dry_fraction"][-1]) if n else 0.0,
            "X_max": float(last["event_X_max"][-1]) if n else 0.0,
            "X_0": float(last["event_X_0"][-1]) if n else 0.0,
            "stop_reason": str(last["stop_reason"]),
            "all_converged": bool(
                np.all(last["event_converged"]) and np.all(last["event_p_steps_converged"])
            ),
            "wall_time_s": float(last["wall_time_s"]),
        }
    return {
        "path": str(path),
        "manifest": m,
        "checkpoints": ckpts,
        "snapshots": [k for k, _ in _numbered(path / SNAP_DIR, _SNAP_PREFIX)],
        "state": state,
    }
