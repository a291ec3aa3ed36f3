"""Run directories: the manifest, checkpoints, snapshots, ``events.csv``, and :func:`load_run`.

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

**Crash safety.** Every file except ``events.csv`` is written atomically
(:func:`jaxcrack.files.atomic_write`): a reader sees either the previous complete file or the
new complete file, never a torn one, whatever moment the process is killed. The two newest
checkpoints are kept, and each one carries a SHA-256 over its arrays (see
:func:`~jaxcrack.files.array_checksum`), so a checkpoint damaged later (a truncated copy, a bad
disk) is detected and the previous one is used. ``events.csv`` is an append-only log; on resume
it is rewritten from the checkpoint, so lines written after the checkpoint are dropped. Nothing
is ever updated in place (the failure mode of HDF5 files killed mid-write).

The per-event columns of the checkpoints (``event_<name>``) and of ``events.csv`` come from the
event schema (:mod:`jaxcrack.schema`). The manifest's ``options`` are
:meth:`jaxcrack.options.RunOptions.to_dict`; with the lattice, the parameters and the SHA-256 of
gamma they make the run's :func:`fingerprint`. Running into a directory and resuming it is
:mod:`jaxcrack.runloop`.
"""

from __future__ import annotations

import hashlib
import io as _io
import json
import uuid
from pathlib import Path

import numpy as np

from ._checks import require_x64
from .checkpoints import (
    CKPT_DIR,
    FORMAT_VERSION,
    SNAP_DIR,
    checkpoint_arrays,
    checkpoint_file,
    events_csv_bytes,
    list_checkpoints,
    list_snapshots,
    load_snapshots,
    read_checkpoint,
    resume_point_from,
    write_snapshot,
)
from .files import (
    CheckpointError,
    RunDirError,
    atomic_write,
    file_sha256,
    json_bytes,
    npz_bytes,
    sha256_bytes,
    utc_now,
)
from .options import (
    DEFAULT_GTOL,
    OMITTED_AT_DEFAULT,
    RUN_OPTION_NAMES,
    current_options,
    restored_options,
)
from .schema import COLUMNS, STOP_REASONS, checkpoint_key

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST",
    "GAMMA_FILE",
    "EVENTS_CSV",
    "CKPT_DIR",
    "SNAP_DIR",
    "PARAM_KEYS",
    "RunDirError",
    "CheckpointError",
    "params_dict",
    "fingerprint",
    "new_manifest",
    "read_manifest",
    "check_manifest",
    "write_manifest",
    "verify_run",
    "check_major_version",
    "check_expected",
    "prepare_dir",
    "remove_run_files",
    "lattice_from",
    "params_from",
    "read_gamma",
    "load_gamma_file",
    "latest_checkpoint",
    "load_run",
    "save_run",
    "run_summary",
]

FORMAT = "jaxcrack-run"
MANIFEST = "run.json"
GAMMA_FILE = "gamma.npy"
EVENTS_CSV = "events.csv"
PARAM_KEYS = ("K", "G", "dgamma", "nu", "b", "dp")


def _major(version: str) -> str:
    return str(version).split(".")[0]


# --------------------------------------------------------------------------------------------
# Manifest
# --------------------------------------------------------------------------------------------


def params_dict(params) -> dict:
    """The parameters of a :class:`~jaxcrack.Params` as the manifest stores them (floats)."""
    return {k: float(getattr(params, k)) for k in PARAM_KEYS}


def fingerprint(lattice_d: dict, params_d: dict, gamma_sha: str, options: dict) -> str:
    """SHA-256 of what defines a run: lattice sizes, parameters, gamma's SHA-256 and the run
    options (a dict of :data:`~jaxcrack.options.RUN_OPTION_NAMES`), as JSON with sorted keys."""
    blob = json.dumps(
        {"lattice": lattice_d, "params": params_d, "gamma_sha256": gamma_sha, "options": options},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _gamma_npy_bytes(gamma) -> bytes:
    buf = _io.BytesIO()
    np.save(buf, np.asarray(gamma, dtype=np.float64), allow_pickle=False)
    return buf.getvalue()


def new_manifest(lattice, params, gamma, gamma_source, options, cadence, versions):
    """``(manifest, gamma.npy bytes)`` of a new run; ``options``: the run options dict."""
    gamma_bytes = _gamma_npy_bytes(gamma)
    lattice_d = {"nx": int(lattice.nx), "ny": int(lattice.ny)}
    params_d = params_dict(params)
    gsha = sha256_bytes(gamma_bytes)
    m = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "run_id": uuid.uuid4().hex,
        "created": utc_now(),
        "updated": utc_now(),
        "lattice": lattice_d,
        "params": params_d,
        "gamma": {"file": GAMMA_FILE, "sha256": gsha, "source": gamma_source},
        "options": options,
        "checkpointing": cadence,
        "fingerprint": fingerprint(lattice_d, params_d, gsha, options),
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


def read_manifest(path) -> dict:
    """``run.json`` of a run directory as a dict; :class:`RunDirError` if it is not one."""
    path = Path(path)
    f = path / MANIFEST
    if not f.is_file():
        raise RunDirError(f"{path} is not a jaxcrack run directory (no {MANIFEST})")
    try:
        m = json.loads(f.read_bytes().decode("utf-8"))
    except (OSError, ValueError) as exc:
        raise RunDirError(f"{f} cannot be read: {exc}") from exc
    if not isinstance(m, dict):
        raise RunDirError(
            f"{f} is not a jaxcrack run manifest (a JSON {_json_type(m)}, not an object)"
        )
    if m.get("format") != FORMAT:
        raise RunDirError(f"{f} is not a jaxcrack run manifest (format {m.get('format')!r})")
    fv = m.get("format_version")
    if isinstance(fv, int) and not isinstance(fv, bool) and fv > FORMAT_VERSION:
        raise RunDirError(
            f"{path} uses run-directory format version {fv}; this jaxcrack "
            f"reads up to version {FORMAT_VERSION}. Upgrade jaxcrack."
        )
    check_manifest(m, f)
    return m


def _json_type(x) -> str:
    names = {dict: "object", list: "array", str: "string", bool: "boolean", type(None): "null"}
    return names.get(type(x), "number")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)


def _opt(pred):
    return lambda x: x is None or pred(x)


_STATUSES = ("running", "finished", "interrupted", "failed")

# The documented manifest fields (README, "Command line and result files"): field, required,
# test, what the test wants. Nested fields are written "a.b".
_FIELDS = (
    ("format_version", True, lambda x: _is_int(x) and x >= 1, "an integer >= 1"),
    ("run_id", True, lambda x: isinstance(x, str), "a string"),
    ("lattice", True, lambda x: isinstance(x, dict), "an object"),
    ("lattice.nx", True, lambda x: _is_int(x) and x >= 1, "an integer >= 1"),
    ("lattice.ny", True, lambda x: _is_int(x) and x >= 1, "an integer >= 1"),
    ("params", True, lambda x: isinstance(x, dict), "an object"),
    *((f"params.{k}", True, _is_num, "a finite number") for k in PARAM_KEYS),
    ("gamma", True, lambda x: isinstance(x, dict), "an object"),
    ("gamma.sha256", True, lambda x: isinstance(x, str), "a string"),
    ("gamma.source", False, _opt(lambda x: isinstance(x, dict)), "an object or null"),
    ("options", True, lambda x: isinstance(x, dict), "an object"),
    ("stops", False, lambda x: isinstance(x, dict), "an object"),
    ("checkpointing", False, lambda x: isinstance(x, dict), "an object"),
    ("checkpointing.every_events", False, _opt(_is_int), "an integer or null"),
    ("checkpointing.every_seconds", False, _opt(_is_num), "a number or null"),
    ("checkpointing.keep", False, _is_int, "an integer"),
    ("fingerprint", True, lambda x: isinstance(x, str), "a string"),
    ("versions", True, lambda x: isinstance(x, dict), "an object"),
    ("versions.jaxcrack", True, lambda x: isinstance(x, str), "a string"),
    ("versions.jax", False, _opt(lambda x: isinstance(x, str)), "a string"),
    ("versions.backend", False, _opt(lambda x: isinstance(x, str)), "a string"),
    ("sessions", False, lambda x: isinstance(x, list), "an array"),
    ("status", True, lambda x: x in _STATUSES, f"one of {list(_STATUSES)}"),
    ("stop_reason", False, lambda x: isinstance(x, str), "a string"),
    ("error", False, _opt(lambda x: isinstance(x, str)), "a string or null"),
    ("n_events", True, lambda x: _is_int(x) and x >= 0, "an integer >= 0"),
    ("latest_checkpoint", False, _opt(lambda x: isinstance(x, str)), "a string or null"),
    ("onset_index", False, _opt(_is_int), "an integer or null"),
    ("p_max_index", False, _opt(_is_int), "an integer or null"),
    ("failed_event", False, _opt(_is_int), "an integer or null"),
    ("n_nonconverged", False, lambda x: _is_int(x) and x >= 0, "an integer >= 0"),
    ("wall_time_s", False, lambda x: _is_num(x) and x >= 0, "a number >= 0"),
    ("label", False, _opt(lambda x: isinstance(x, str)), "a string or null"),
    ("resumable", False, lambda x: isinstance(x, bool), "true or false"),
)
_MISSING = object()


def check_manifest(m, f="run.json") -> None:
    """:class:`RunDirError` naming the file ``f`` and the first field of the manifest ``m`` that
    is missing or of the wrong type (the schema of the README's ``run.json`` row). Every reader
    of a run directory (:func:`read_manifest`) goes through it."""
    for name, required, ok, want in _FIELDS:
        head, _, leaf = name.rpartition(".")
        parent = m.get(head, _MISSING) if head else m
        if not isinstance(parent, dict):
            continue  # reported as the parent's error
        value = parent.get(leaf, _MISSING)
        if value is _MISSING:
            if required:
                raise RunDirError(f"{f} is not a valid run manifest: field {name!r} is missing")
            continue
        if not ok(value):
            raise RunDirError(
                f"{f} is not a valid run manifest: field {name!r} must be {want}, "
                f"got {json.dumps(value)[:60]}"
            )


def verify_run(path, manifest: dict) -> list[str]:
    """What in the run directory ``path`` does not match its manifest: the fingerprint over
    lattice, parameters, gamma's SHA-256 and options (a hand-edited ``run.json``), and the
    SHA-256 of ``gamma.npy``. An empty list when both match."""
    path = Path(path)
    out = []
    fp = fingerprint(
        manifest["lattice"], manifest["params"], manifest["gamma"]["sha256"], manifest["options"]
    )
    if fp != manifest["fingerprint"]:
        out.append(
            f"the lattice, parameters or options in {path / MANIFEST} do not match the "
            "fingerprint the run was started with (the manifest was edited?)"
        )
    f = path / GAMMA_FILE
    try:
        ok = file_sha256(f) == manifest["gamma"]["sha256"]
    except OSError as exc:
        out.append(f"{f} cannot be read: {exc.strerror or exc}")
    else:
        if not ok:
            out.append(f"{f} does not match the SHA-256 recorded in {MANIFEST} (corrupted?)")
    return out


def write_manifest(path: Path, manifest: dict) -> None:
    """Stamp ``updated`` and write ``run.json`` atomically."""
    manifest["updated"] = utc_now()
    atomic_write(path / MANIFEST, json_bytes(manifest))


def check_major_version(path: Path, manifest: dict, action: str) -> None:
    """:class:`RunDirError` unless the run was written by this major version of jaxcrack."""
    from ._version import __version__

    theirs = manifest.get("versions", {}).get("jaxcrack", "?")
    if _major(theirs) != _major(__version__):
        raise RunDirError(
            f"refusing to {action} {path}: it was written by jaxcrack {theirs}, this is jaxcrack "
            f"{__version__} (different major version); use jaxcrack {_major(theirs)}.x"
        )


def _diff(a: dict, b: dict) -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            out.append(f"{k}: {a.get(k)!r} in the run directory, {b.get(k)!r} given")
    return out


def check_expected(path, manifest: dict, expect: dict | None) -> None:
    """Raise :class:`RunDirError` naming every setting in ``expect`` (lattice sizes,
    parameters, run options; ``None`` values ignored) that differs from the run's."""
    if not expect:
        return
    given = {k: v for k, v in expect.items() if v is not None}
    have = {
        **manifest["lattice"],
        **manifest["params"],
        **restored_options(current_options(manifest)),
    }
    unknown = sorted(set(given) - set(have))
    if unknown:
        raise RunDirError(f"unknown run settings {unknown}")
    diffs = _diff({k: have[k] for k in given}, given)
    if diffs:
        raise RunDirError(
            f"refusing to resume {path} with different settings (" + "; ".join(diffs) + ")"
        )


def prepare_dir(path: Path, fingerprint_args, overwrite: bool) -> None:
    """Refuse a directory that already holds a run (clearly), unless ``overwrite``.
    ``fingerprint_args``: ``(lattice, params, gamma SHA-256, options)`` of the new run."""
    if (path / MANIFEST).exists():
        try:
            m, why = read_manifest(path), None
        except RunDirError as exc:
            m, why = None, exc
        if overwrite:
            return
        if m is None:
            raise RunDirError(
                f"{path} holds an unreadable {MANIFEST} ({why}); choose another --out"
            )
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


def remove_run_files(path: Path) -> None:
    """Delete the run files of ``path`` (manifest, gamma, events.csv, checkpoints, snapshots)."""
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


def lattice_from(manifest):
    """The :class:`~jaxcrack.TriangularLattice` of a manifest."""
    from .lattice import TriangularLattice

    lat = manifest["lattice"]
    return TriangularLattice(int(lat["nx"]), int(lat["ny"]))


def params_from(manifest):
    """The :class:`~jaxcrack.Params` of a manifest."""
    from .params import Params

    p = manifest["params"]
    return Params(p["K"], p["G"], p["dgamma"], nu=p["nu"], b=p["b"], dp=p["dp"])


def read_gamma(path: Path, manifest: dict) -> np.ndarray:
    """``gamma.npy`` of a run directory, checked against the manifest's SHA-256."""
    f = path / GAMMA_FILE
    try:
        data = f.read_bytes()
    except OSError as exc:
        raise RunDirError(f"{f} cannot be read: {exc}") from exc
    want = manifest["gamma"]["sha256"]
    if sha256_bytes(data) != want:
        raise RunDirError(f"{f} does not match the SHA-256 recorded in {MANIFEST} (corrupted?)")
    return np.load(_io.BytesIO(data), allow_pickle=False)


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
            try:
                g = np.loadtxt(file, dtype=np.float64).ravel()
            except ValueError as exc:  # not numbers, or not UTF-8 text
                raise ValueError(f"gamma_file {file} cannot be read as text: {exc}") from None
    except ValueError:
        raise
    except Exception as exc:
        raise ValueError(f"gamma_file {file} cannot be read: {exc}") from exc
    return check_gamma(g, lattice)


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


# --------------------------------------------------------------------------------------------
# Reading and writing whole results
# --------------------------------------------------------------------------------------------


def load_run(path, *, on_message=None):
    """The :class:`~jaxcrack.SimulationResult` stored in the run directory ``path``.

    It is the result :func:`jaxcrack.simulate` returned (or would return) for the state of the
    newest valid checkpoint: for a finished run, equal to the uninterrupted simulate call
    (events, observables, final state, snapshots); for an unfinished one, the state so far with
    stop reason ``"interrupted"``, ``"failed"`` or ``"running"`` (a run still going or killed).
    Raises :class:`RunDirError` when ``path`` holds no usable run.
    """
    require_x64()
    from .results import Snapshot, make_result

    path = Path(path)
    manifest = read_manifest(path)
    problems = verify_run(path, manifest)
    if problems:
        raise RunDirError(f"refusing to load {path}: " + "; ".join(problems))
    found = latest_checkpoint(path, manifest, on_message=on_message)
    if found is None:
        raise RunDirError(f"{path} holds no valid checkpoint yet")
    n, f, arrays = found
    lattice = lattice_from(manifest)
    params = params_from(manifest)
    gamma = read_gamma(path, manifest)
    snaps = load_snapshots(path, manifest, [int(k) for k in arrays["snapshot_events"]], on_message)
    point = resume_point_from(arrays, snaps)
    reason = str(arrays["stop_reason"])
    if reason == "running" and manifest.get("status") in ("interrupted", "failed"):
        reason = manifest["status"]
    if not snaps or snaps[-1].event != n:
        p_index = int(arrays["p_index"])
        final = Snapshot(n, p_index * float(params.dp), p_index, arrays["u"], arrays["phi"])
        snaps = snaps + [final]
    opts = manifest.get("options", {})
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
    require_x64()
    from .results import ResumePoint
    from .step import InvasionState

    path = Path(path)
    if (path / MANIFEST).exists() and not overwrite:
        raise RunDirError(f"{path} already holds a run; pass overwrite=True to replace it")
    if overwrite:
        remove_run_files(path)
    options = {k: None for k in RUN_OPTION_NAMES if k not in OMITTED_AT_DEFAULT}
    options.update(solver=result.solver, gtol=float(result.gtol))
    manifest, gamma_bytes = new_manifest(
        result.lattice, result.params, result.gamma, None, options, {"keep": 2}, result.versions
    )
    manifest["resumable"] = False
    manifest["onset_index"] = int(result.onset_index)
    path.mkdir(parents=True, exist_ok=True)
    (path / CKPT_DIR).mkdir(exist_ok=True)
    (path / SNAP_DIR).mkdir(exist_ok=True)
    atomic_write(path / GAMMA_FILE, gamma_bytes)
    ev, obs = result.events, result.observables
    cols = {
        name: np.asarray(getattr(ev if name in ev._fields else obs, name), dtype=dtype)
        for name, dtype in COLUMNS
    }
    dp, dgamma = float(result.params.dp), float(result.params.dgamma)
    atomic_write(path / EVENTS_CSV, events_csv_bytes(cols, dp, dgamma))
    snaps = list(result.snapshots)
    final_in_list = bool(snaps) and snaps[-1].event == result.n_events
    keep = snaps[:-1] if final_in_list else snaps
    for s in snaps:
        write_snapshot(path, manifest, s)

    reason = STOP_REASONS.index(result.stop_reason) if result.stop_reason in STOP_REASONS else 0
    state = InvasionState(result.u, result.phi, result.p_index, result.n_events, True, reason)
    point = ResumePoint(state, cols, keep, result.onset_index, None)

    class _Saved:  # the part of the Runner interface checkpoint_arrays reads
        def resume_point(self, lane=0):
            return point

        def stop_reason(self, lane=0):
            return result.stop_reason

    _Saved.dp = dp
    arrays = checkpoint_arrays(_Saved(), manifest, 0.0)
    f = checkpoint_file(path, result.n_events)
    atomic_write(f, npz_bytes(arrays))
    manifest.update(
        status="finished",
        stop_reason=result.stop_reason,
        n_events=result.n_events,
        latest_checkpoint=f"{CKPT_DIR}/{f.name}",
    )
    write_manifest(path, manifest)
    return path


def run_summary(path) -> dict:
    """What ``jaxcrack info`` prints, as a dict: manifest fields, what does not match it
    (``problems``, see :func:`verify_run`), the checkpoints and whether they verify, the
    snapshots, and the last checkpointed state (p, (p-1)/dgamma, dry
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

        def final(name):
            return float(last[checkpoint_key(name)][-1]) if n else 0.0

        state = {
            "n_events": n,
            "p": float(last["p"]),
            "p_index": int(last["p_index"]),
            "(p-1)/dgamma": (float(last["p"]) - 1.0) / dg,
            "dry_fraction": final("dry_fraction"),
            "X_max": final("X_max"),
            "X_0": final("X_0"),
            "stop_reason": str(last["stop_reason"]),
            "all_converged": bool(
                np.all(last[checkpoint_key("converged")])
                and np.all(last[checkpoint_key("p_steps_converged")])
            ),
            "wall_time_s": float(last["wall_time_s"]),
        }
    return {
        "path": str(path),
        "problems": verify_run(path, m),
        "manifest": m,
        "checkpoints": ckpts,
        "snapshots": [k for k, _ in list_snapshots(path)],
        "state": state,
    }
