"""The files of a sweep directory: point directories, ``point.json``, ``sweep.json`` and the
checksummed completion markers (layout in :mod:`jaxcrack.sweep`).

**Completion.** A point is complete only when ``complete.json`` exists and verifies
(:func:`marker_state`): it is written atomically (:func:`jaxcrack.files.atomic_write`) after
every seed has finished (:func:`write_marker`), and holds the SHA-256 of every output file of
every seed (run.json, gamma.npy, events.csv, checkpoints, snapshots) plus a SHA-256 of itself.
A finished seed is kept only when its files verify (:func:`verify_seed_dir`: manifest,
checkpoint and snapshot checksums, gamma checksum, and events.csv equal to the table in the
final checkpoint). A marker that does not verify is never accepted.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from . import checkpoints, rundir
from .files import atomic_write, file_sha256, json_bytes, utc_now
from .options import RUN_OPTION_NAMES, restored_options
from .sweep_spec import FORMAT_VERSION, POINT_FORMAT, Point, SpecError, SweepSpec, canonical_json

__all__ = [
    "POINTS_DIR",
    "POINT_JSON",
    "MARKER",
    "SWEEP_JSON",
    "MARKER_FORMAT",
    "point_dir",
    "seed_dir_name",
    "ensure_point_json",
    "expected_settings",
    "verify_seed_dir",
    "write_marker",
    "marker_state",
    "write_listing",
    "listed_points",
]

POINTS_DIR = "points"
POINT_JSON = "point.json"
MARKER = "complete.json"
SWEEP_JSON = "sweep.json"
MARKER_FORMAT = "jaxcrack-sweep-point-complete"


def point_dir(sweep_dir, point: Point) -> Path:
    """``SWEEP_DIR/points/<hash>``."""
    return Path(sweep_dir) / POINTS_DIR / point.hash


def seed_dir_name(seed: int) -> str:
    """``seed-<s>``, the run directory of one seed inside a point directory."""
    return f"seed-{int(seed)}"


def _point_json(point: Point) -> dict:
    return {
        "format": POINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "hash": point.hash,
        "canonical_sha256": hashlib.sha256(canonical_json(point.params).encode()).hexdigest(),
        "params": point.params,
    }


def ensure_point_json(pdir: Path, point: Point) -> None:
    """Write ``point.json`` unless it already holds exactly these parameters (then the file is
    left untouched); refuse a directory that holds another point (a hash collision)."""
    f = pdir / POINT_JSON
    if f.is_file():
        try:
            have = json.loads(f.read_text())
        except ValueError:
            have = None
        if have is not None and have.get("params") == point.params:
            return
        if have is not None and have.get("hash") == point.hash and "params" in have:
            raise SpecError(
                f"{pdir} holds another point with the same hash (parameters "
                f"{have['params']}); this should not happen, remove the directory"
            )
    pdir.mkdir(parents=True, exist_ok=True)
    atomic_write(f, json_bytes(_point_json(point)))


def _output_files(run_dir: Path) -> list[str]:
    """Output files of a run directory, as sorted relative POSIX paths (not figures, not the
    lock, not temporary files)."""
    names = (rundir.MANIFEST, rundir.GAMMA_FILE, rundir.EVENTS_CSV)
    out = [n for n in names if (run_dir / n).is_file()]
    for sub in (checkpoints.CKPT_DIR, checkpoints.SNAP_DIR):
        d = run_dir / sub
        if d.is_dir():
            out += [f"{sub}/{f.name}" for f in d.iterdir() if f.name.endswith(".npz")]
    return sorted(out)


def expected_settings(params: dict) -> dict:
    """The settings of a seed's run directory that must equal the point's (the ``expect`` of
    :func:`jaxcrack.rundir.check_expected`)."""
    keys = ("nx", "ny", "K", "G", "dgamma", "nu", "b", "dp", *RUN_OPTION_NAMES)
    # A point hashed without an option of OMITTED_AT_DEFAULT has it at its default.
    params = restored_options(params)
    return {k: params[k] for k in keys}


def verify_seed_dir(run_dir, params: dict, seed: int) -> tuple[bool, str | None]:
    """Whether ``run_dir`` holds a finished run of this point and seed whose files all verify:
    manifest status ``finished``, its newest checkpoint is the one named in the manifest and
    passes its SHA-256, every snapshot it lists passes its SHA-256, gamma.npy matches the
    manifest's SHA-256, and events.csv is byte-equal to the event table of that checkpoint.
    Returns ``(ok, reason it is not)``; raises :class:`jaxcrack.rundir.RunDirError` when the
    directory holds a run with other parameters or another seed."""
    run_dir = Path(run_dir)
    try:
        m = rundir.read_manifest(run_dir)
    except rundir.RunDirError as exc:
        return False, str(exc)
    src = (m.get("gamma") or {}).get("source") or {}
    if src.get("seed") != seed:
        raise rundir.RunDirError(f"{run_dir} holds the run of seed {src.get('seed')!r}, not {seed}")
    rundir.check_expected(run_dir, m, expected_settings(params))
    if m.get("status") != "finished":
        return False, f"status {m.get('status')}"
    ckpts = checkpoints.list_checkpoints(run_dir)
    if not ckpts or f"{checkpoints.CKPT_DIR}/{ckpts[-1][1].name}" != m.get("latest_checkpoint"):
        return False, "the newest checkpoint is not the one in run.json"
    try:
        arrays = checkpoints.read_checkpoint(ckpts[-1][1], m)
        for k in arrays["snapshot_events"]:
            checkpoints.read_snapshot(checkpoints.snapshot_file(run_dir, int(k)), m)
        gamma_ok = file_sha256(run_dir / rundir.GAMMA_FILE) == m["gamma"]["sha256"]
        events = (run_dir / rundir.EVENTS_CSV).read_bytes()
    except (rundir.CheckpointError, OSError) as exc:
        return False, str(exc)
    if not gamma_ok:
        return False, "gamma.npy fails its SHA-256"
    cols = checkpoints.resume_point_from(arrays, []).columns
    p = m["params"]
    if events != checkpoints.events_csv_bytes(cols, float(p["dp"]), float(p["dgamma"])):
        return False, "events.csv differs from the event table of the final checkpoint"
    return True, None


def _marker_body(point: Point, seeds_info: dict) -> dict:
    from ._version import __version__

    return {
        "format": MARKER_FORMAT,
        "format_version": FORMAT_VERSION,
        "hash": point.hash,
        "canonical_sha256": hashlib.sha256(canonical_json(point.params).encode()).hexdigest(),
        "jaxcrack_version": __version__,
        "seeds": seeds_info,
    }


def _marker_sha(body: dict) -> str:
    blob = json.dumps({k: v for k, v in body.items() if k != "marker_sha256"}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def write_marker(pdir: Path, point: Point) -> dict:
    """Verify every seed of ``point`` and write ``complete.json`` atomically with the SHA-256
    of each seed's output files. Raises :class:`RuntimeError` when a seed does not verify."""
    info = {}
    for s in point.seeds:
        rd = pdir / seed_dir_name(s)
        ok, why = verify_seed_dir(rd, point.params, s)
        if not ok:
            raise RuntimeError(f"seed {s} of point {point.index} does not verify: {why}")
        m = rundir.read_manifest(rd)
        info[str(s)] = {
            "dir": seed_dir_name(s),
            "n_events": int(m["n_events"]),
            "stop_reason": m["stop_reason"],
            "wall_time_s": float(m.get("wall_time_s", 0.0)),
            "files": {name: file_sha256(rd / name) for name in _output_files(rd)},
        }
    body = _marker_body(point, info)
    body["completed"] = utc_now()
    body["marker_sha256"] = _marker_sha(body)
    atomic_write(pdir / MARKER, json_bytes(body))
    return body


def marker_state(pdir, point: Point) -> tuple[str, str | None]:
    """``("complete", None)`` when ``complete.json`` verifies against ``point`` and every listed
    file's SHA-256; ``("absent", None)`` without a marker; ``("invalid", reason)`` otherwise."""
    pdir = Path(pdir)
    f = pdir / MARKER
    if not f.is_file():
        return "absent", None
    try:
        body = json.loads(f.read_text())
        if not isinstance(body, dict) or body.get("format") != MARKER_FORMAT:
            return "invalid", "not a completion marker"
        if body.get("marker_sha256") != _marker_sha(body):
            return "invalid", "the marker fails its own SHA-256"
        want = hashlib.sha256(canonical_json(point.params).encode()).hexdigest()
        if body.get("hash") != point.hash or body.get("canonical_sha256") != want:
            return "invalid", "the marker belongs to other parameters"
        if sorted(body["seeds"]) != sorted(str(s) for s in point.seeds):
            return "invalid", "the marker lists other seeds"
        for s, entry in body["seeds"].items():
            rd = pdir / entry["dir"]
            if not entry["files"]:
                return "invalid", f"seed {s} lists no files"
            for name, sha in entry["files"].items():
                if not (rd / name).is_file():
                    return "invalid", f"seed {s}: {name} is missing"
                if file_sha256(rd / name) != sha:
                    return "invalid", f"seed {s}: {name} fails its SHA-256"
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        return "invalid", f"unreadable marker ({type(exc).__name__}: {exc})"
    return "complete", None


def write_listing(sweep_dir, spec: SweepSpec) -> None:
    """Create the sweep directory and write ``sweep.json`` (the points in order, with their
    hashes and canonical parameters, and the spec text), unless it already holds exactly that."""
    sweep_dir = Path(sweep_dir)
    (sweep_dir / POINTS_DIR).mkdir(parents=True, exist_ok=True)
    listing = {
        "format": "jaxcrack-sweep",
        "format_version": FORMAT_VERSION,
        "source": spec.source,
        "x0_max": spec.x0_max,
        "cadence": spec.cadence,
        "points": [{"index": p.index, "hash": p.hash, "params": p.params} for p in spec.points],
        "spec": spec.text,
    }
    data = json_bytes(listing)
    f = sweep_dir / SWEEP_JSON
    if not (f.is_file() and f.read_bytes() == data):
        try:
            atomic_write(f, data)
        except FileNotFoundError:
            # job-array tasks on other nodes may write the same listing at the same moment
            # (and, with equal pids, the same temporary name); theirs is as good as ours
            if not (f.is_file() and f.read_bytes() == data):
                raise


def listed_points(sweep_dir: Path) -> list[Point]:
    """The points of ``sweep.json`` (empty when it is missing or unreadable)."""
    f = sweep_dir / SWEEP_JSON
    if not f.is_file():
        return []
    try:
        listing = json.loads(f.read_text())
        return [Point(int(p["index"]), p["params"], p["hash"]) for p in listing["points"]]
    except (ValueError, KeyError, TypeError):
        return []
