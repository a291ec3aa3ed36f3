"""Parameter sweeps: a TOML grid or list of points, one directory per point, dask execution.

A **point** is one parameter set (lattice size, K, G, dgamma, nu, b, dp, stop conditions and
solver options) together with its list of seeds. The seeds of a point form the ensemble that
the paper averages over ("average of X_1 over eight numerical simulations"), so a point owns one
run directory per seed and ``summarize`` writes one CSV row per point, aggregated over its seeds
(alpha' from the seed-averaged X_1 at equal X_0, means of the other observables).

Layout of a sweep directory::

    SWEEP_DIR/sweep.json                        the points of the last `jaxcrack sweep` (order,
                                                hash, canonical parameters) and the spec text
    SWEEP_DIR/points/<hash>/point.json          canonical parameters of the point
    SWEEP_DIR/points/<hash>/seed-<s>/           an ordinary run directory (see jaxcrack.io)
    SWEEP_DIR/points/<hash>/complete.json       the completion marker
    SWEEP_DIR/summary.csv, SWEEP_DIR/figures/   written by `jaxcrack summarize`

**Hash.** ``<hash>`` is the first 16 hex digits of the SHA-256 of the canonical parameters as
JSON with sorted keys and no whitespace: floats as ``float`` (JSON writes ``repr(float(x))``), ints
as ints, defaults filled in (``dp`` resolved to ``dgamma/500`` by :class:`jaxcrack.Params`,
``snapshot_every`` resolved as ``jaxcrack run`` does), seeds sorted. It does not depend on the
order of keys in the TOML file, on how a number is spelled (``1e4`` or ``10000``), or on the
checkpoint cadence (which does not change results).

**Completion.** A point is complete only when ``complete.json`` exists and verifies: it is
written atomically (temporary file, fsync, rename, fsync of the folder) after every seed has
finished, and holds the SHA-256 of every output file of every seed (run.json, gamma.npy,
events.csv, checkpoints, snapshots) plus a SHA-256 of itself. A rerun skips complete points
without touching their files. Any other point is redone seed by seed: a finished seed whose
files verify (manifest, checkpoint and snapshot checksums, gamma checksum, and events.csv equal
to the table in the final checkpoint) is kept, an unfinished one is continued with
:func:`jaxcrack.io.resume_dir` (which rewrites events.csv from the checkpoint, so a retried or
rerun task never appends an event twice), a missing one is started. A marker that does not
verify is never accepted; the point is redone (verified) and the marker rewritten.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import sys
import time
import uuid
from pathlib import Path

__all__ = [
    "SweepSpec",
    "Point",
    "load_spec",
    "spec_from_dict",
    "parse_seeds",
    "canonical_json",
    "point_hash",
    "run_seed",
    "run_point",
    "run_sweep",
    "marker_state",
    "verify_seed_dir",
    "summarize",
    "SUMMARY_COLUMNS",
    "MARKER",
]

POINTS_DIR = "points"
POINT_JSON = "point.json"
MARKER = "complete.json"
SWEEP_JSON = "sweep.json"
MARKER_FORMAT = "jaxcrack-sweep-point-complete"
POINT_FORMAT = "jaxcrack-sweep-point"
FORMAT_VERSION = 1
HASH_CHARS = 16
TABLES = ("sweep", "base", "grid", "points")
SWEEP_KEYS = {"out": str, "x0_max": float}
# Settings of the checkpoint cadence: allowed in [base] only, not hashed (they do not change
# the results of a run).
CADENCE_KEYS = ("checkpoint_every", "checkpoint_seconds", "keep_checkpoints")
# Seconds a task waits for a run directory still locked by a dying earlier attempt.
LOCK_WAIT_S = 60.0


def _run_keys():
    from .cli import RUN_KEYS

    return RUN_KEYS


def point_keys() -> tuple[str, ...]:
    """Keys of a point: every `jaxcrack run` option except out, seed, gamma_file and the
    checkpoint cadence, plus ``seeds`` (the ensemble) and ``size`` (sets nx = ny)."""
    skip = {"out", "seed", "gamma_file", *CADENCE_KEYS}
    return tuple(k for k in _run_keys() if k not in skip) + ("seeds", "size")


class SpecError(ValueError):
    """Invalid sweep specification (exit code 2); the message names the key and the range."""


@dataclasses.dataclass(frozen=True)
class Point:
    """One point of a sweep.

    index: position in the expanded spec (grid in sorted-key order, then [[points]]);
    params: canonical parameters (JSON scalars; ``seeds`` a sorted list of ints);
    hash: the first 16 hex digits of SHA-256 of :func:`canonical_json` of ``params``.
    """

    index: int
    params: dict
    hash: str

    @property
    def seeds(self) -> list[int]:
        return list(self.params["seeds"])

    def describe(self) -> str:
        p = self.params
        return (
            f"{p['nx']}x{p['ny']} K={p['K']:g} G={p['G']:g} dgamma={p['dgamma']:g} "
            f"nu={p['nu']:g} seeds={_seeds_text(p['seeds'])}"
        )


@dataclasses.dataclass
class SweepSpec:
    """A validated sweep: ``points`` (distinct hashes), the checkpoint ``cadence`` of every run,
    ``x0_max`` (window of the alpha' fit), ``out`` (sweep directory from the file, or None) and
    the spec ``text`` and ``source`` file name."""

    points: list[Point]
    cadence: dict
    x0_max: float = 1.0
    out: str | None = None
    text: str = ""
    source: str = "<dict>"


# --------------------------------------------------------------------------------------------
# Spec parsing and validation (pure; nothing is compiled)
# --------------------------------------------------------------------------------------------


def _seeds_text(seeds) -> str:
    s = list(seeds)
    if len(s) > 1 and s == list(range(s[0], s[-1] + 1)):
        return f"{s[0]}:{s[-1] + 1}"
    return ",".join(map(str, s))


def parse_seeds(value, where: str = "seeds") -> list[int]:
    """Seeds from an int, a list of ints, or a string ``START:STOP[:STEP]`` (STOP exclusive, as
    in Python) or ``"a,b,c"``. Returns a sorted list of distinct ints >= 0; raises
    :class:`SpecError` naming ``where`` on anything else (``8:0`` is an empty range)."""
    form = "an int >= 0, a list of them, or 'START:STOP[:STEP]' with 0 <= START < STOP"
    if isinstance(value, bool):
        raise SpecError(f"{where} must be {form}; got {value!r}")
    if isinstance(value, int):
        out = [value]
    elif isinstance(value, str):
        text = value.strip()
        try:
            parts = [int(x) for x in text.split(":" if ":" in text else ",")]
        except ValueError:
            raise SpecError(f"{where} must be {form}; got {value!r}") from None
        if ":" not in text:
            out = parts
        elif len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] < 1):
            raise SpecError(f"{where} must be {form}; got {value!r}")
        else:
            out = list(range(*parts))
            if not out or parts[0] < 0:
                raise SpecError(
                    f"{where} range {text!r} is empty or negative; give START:STOP with "
                    "0 <= START < STOP (STOP exclusive), e.g. 0:8"
                )
    elif isinstance(value, (list, tuple)):
        if not value:
            raise SpecError(f"{where} is an empty list; give at least one seed")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int):
                raise SpecError(f"{where} must be {form}; got {v!r} in the list")
            out.append(v)
    else:
        raise SpecError(f"{where} must be {form}; got {value!r}")
    if any(s < 0 for s in out):
        raise SpecError(f"{where}: seeds must be >= 0, got {min(out)}")
    if len(set(out)) != len(out):
        raise SpecError(f"{where}: seed {[s for s in out if out.count(s) > 1][0]} appears twice")
    return sorted(out)


def _coerce(key: str, value, where: str):
    """A TOML value for ``key``, typed as its `jaxcrack run` option (``'none'`` -> None)."""
    if key == "seeds":
        return parse_seeds(value, where)
    if key == "size":
        kind = int
    else:
        from .cli import _config_value

        try:
            v = _config_value(key, value)
        except ValueError as exc:
            raise SpecError(f"{where}: {exc}") from None
        from .cli import NONE

        return None if v is NONE else v
    if isinstance(value, bool) or not isinstance(value, kind):
        raise SpecError(f"{where}: {key} must be an int, got {value!r}")
    return value


def canonical_json(params: dict) -> str:
    """The canonical text that is hashed: sorted keys, no whitespace, floats as ``float``
    (written by ``repr``), NaN and infinities refused."""
    return json.dumps(
        {"format": POINT_FORMAT, "format_version": FORMAT_VERSION, "params": params},
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )


def point_hash(params: dict) -> str:
    """First 16 hex digits of the SHA-256 of :func:`canonical_json` of ``params``."""
    return hashlib.sha256(canonical_json(params).encode()).hexdigest()[:HASH_CHARS]


def _canonical(opts: dict, where: str) -> dict:
    """Validate one point's options with the package's own constructors and checks (so ranges
    are stated once, there) and return its canonical parameters."""
    import warnings

    from . import analytic
    from .cli import RUN_KEYS, default_snapshot_every
    from .invasion import _validate_run
    from .lattice import TriangularLattice
    from .params import Params
    from .relax import check_solver_options

    o = dict(opts)
    try:
        lattice = TriangularLattice(o["nx"], o["ny"])
        with warnings.catch_warnings():
            # a negative Poisson ratio is allowed; the run itself repeats the warning
            warnings.simplefilter("ignore")
            params = Params(o["K"], o["G"], o["dgamma"], nu=o["nu"], b=o["b"], dp=o["dp"])
        if o["snapshot_every"] is None:
            o["snapshot_every"] = default_snapshot_every(o["nx"], o["stop_depth"], o["max_events"])
        _validate_run(
            lattice,
            params,
            o["stop_depth"],
            o["stop_dry_fraction"],
            o["max_events"],
            o["p_max"],
            o["snapshot_every"],
            o["on_nonconvergence"],
            o["start"],
        )
        check_solver_options(o["solver"], o["gtol"], o["maxiter"])
    except ValueError as exc:
        raise SpecError(f"{where}: {exc}") from None
    K, G, dg, nu = float(params.K), float(params.G), float(params.dgamma), params.nu
    drive = float(analytic.max_invasion_drive(K, G, nu))
    if drive < 1.0 - dg:  # every seed fails: the weakest surface cell has gamma >= 1 - dgamma
        raise SpecError(
            f"{where}: K + G = {K + G:g} is below the hardness condition for air invasion; "
            f"need K + G >= about {float(analytic.hardness_threshold(dg, nu)):.6g}"
        )
    canon = {}
    for key in RUN_KEYS:
        if key in ("out", "seed", "gamma_file", *CADENCE_KEYS):
            continue
        kind = RUN_KEYS[key][0]
        v = o[key]
        if key == "dp":
            v = float(params.dp)  # resolved default, so dp omitted == dp = dgamma/500
        if v is None:
            canon[key] = None
        elif kind is float:
            v = float(v)
            if not math.isfinite(v):
                raise SpecError(f"{where}: {key} must be finite, got {v!r}")
            canon[key] = v
        else:
            canon[key] = kind(v)
    canon["seeds"] = list(o["seeds"])
    return canon


def _table(raw, name, where) -> dict:
    t = raw.get(name, {})
    if not isinstance(t, dict):
        raise SpecError(f"{where}: [{name}] must be a table")
    return t


def spec_from_dict(raw: dict, *, source: str = "<dict>", text: str = "") -> SweepSpec:
    """Expand and validate a sweep specification (the parsed TOML).

    Tables: ``[sweep]`` (``out``, ``x0_max``), ``[base]`` (settings shared by all points: any
    point key, the checkpoint cadence), ``[grid]`` (point keys with a non-empty list of values
    each; the Cartesian product, keys taken in sorted order) and ``[[points]]`` (explicit points,
    each over ``[base]``). At least one of ``[grid]`` and ``[[points]]`` is needed; a point key
    is any `jaxcrack run` option except out/seed/gamma_file, plus ``seeds`` (default ``0``) and
    ``size`` (nx = ny = size). Raises :class:`SpecError` naming the key and its valid range.
    """
    from .cli import DEFAULTS

    unknown = sorted(set(raw) - set(TABLES))
    if unknown:
        raise SpecError(
            f"{source}: unknown table or key {unknown[0]!r}; a sweep file has the tables "
            + ", ".join(f"[{t}]" for t in TABLES[:3])
            + " and [[points]]"
        )
    keys = point_keys()
    sweep_t = _table(raw, "sweep", source)
    for k in sweep_t:
        if k not in SWEEP_KEYS:
            raise SpecError(
                f"{source}: unknown key {k!r} in [sweep]; known: {', '.join(SWEEP_KEYS)}"
            )
    x0_max = sweep_t.get("x0_max", 1.0)
    if isinstance(x0_max, bool) or not isinstance(x0_max, (int, float)) or not x0_max > 0:
        raise SpecError(f"{source}: [sweep] x0_max must be a number > 0, got {x0_max!r}")
    out = sweep_t.get("out")
    if out is not None and not isinstance(out, str):
        raise SpecError(f"{source}: [sweep] out must be a string, got {out!r}")

    def norm(table, name, allowed):
        res = {}
        for k, v in table.items():
            key = k.replace("-", "_")
            if key not in allowed:
                hint = " (the checkpoint cadence goes into [base])" if key in CADENCE_KEYS else ""
                raise SpecError(
                    f"{source}: unknown key {k!r} in {name}{hint}; known keys: "
                    + ", ".join(allowed)
                )
            res[key] = v
        return res

    base_raw = norm(_table(raw, "base", source), "[base]", keys + CADENCE_KEYS)
    base = {k: _coerce(k, v, f"{source}: [base] {k}") for k, v in base_raw.items()}
    cadence = {
        "checkpoint_every": DEFAULTS["checkpoint_every"],
        "checkpoint_seconds": DEFAULTS["checkpoint_seconds"],
        "keep_checkpoints": DEFAULTS["keep_checkpoints"],
    }
    for k in CADENCE_KEYS:
        if k in base:
            cadence[k] = base.pop(k)
    try:
        from .io import _check_cadence

        _check_cadence(**cadence)
    except ValueError as exc:
        raise SpecError(f"{source}: [base] {exc}") from None

    grid = norm(_table(raw, "grid", source), "[grid]", keys)
    pts = raw.get("points", [])
    if not isinstance(pts, list) or not all(isinstance(p, dict) for p in pts):
        raise SpecError(f"{source}: points must be an array of tables ([[points]])")
    if not grid and not pts:
        raise SpecError(f"{source}: a sweep needs a [grid] table or [[points]] entries")
    combos = []
    axes = sorted(grid)
    for k in axes:
        vals = grid[k]
        if not isinstance(vals, list):
            raise SpecError(f"{source}: [grid] {k} must be a list of values, got {vals!r}")
        if not vals:
            raise SpecError(f"{source}: [grid] {k} is an empty list; give at least one value")
        grid[k] = [_coerce(k, v, f"{source}: [grid] {k}[{i}]") for i, v in enumerate(vals)]
    if axes:
        for values in itertools.product(*(grid[k] for k in axes)):
            combos.append((dict(zip(axes, values, strict=True)), "grid"))
    for i, p in enumerate(pts):
        p = norm(p, f"points[{i}]", keys)
        combos.append(
            ({k: _coerce(k, v, f"{source}: points[{i}] {k}") for k, v in p.items()}, f"points[{i}]")
        )

    points, seen = [], {}
    for i, (combo, origin) in enumerate(combos):
        o = {k: DEFAULTS[k] for k in keys if k in DEFAULTS}
        o["seeds"] = [DEFAULTS["seed"]]
        for layer in (base, combo):
            if "size" in layer:
                if "nx" in layer or "ny" in layer:
                    raise SpecError(f"{source}: {origin}: give size or nx/ny, not both")
                o["nx"] = o["ny"] = layer["size"]
            o.update({k: v for k, v in layer.items() if k != "size"})
        where = f"{source}: point {i} ({origin}: " + ", ".join(f"{k}={v}" for k, v in combo.items())
        canon = _canonical(o, where + ")")
        h = point_hash(canon)
        if h in seen:
            raise SpecError(f"{where}) is the same point as point {seen[h]}; remove one of them")
        seen[h] = i
        points.append(Point(i, canon, h))
    return SweepSpec(points, cadence, float(x0_max), out, text, source)


def load_spec(file) -> SweepSpec:
    """Read and validate a sweep TOML file (see :func:`spec_from_dict`)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        text = Path(file).read_text()
    except OSError as exc:
        raise SpecError(f"sweep file {file} cannot be read: {exc.strerror}") from exc
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"sweep file {file} is not valid TOML: {exc}") from exc
    return spec_from_dict(raw, source=str(file), text=text)


# --------------------------------------------------------------------------------------------
# Files of a point: point.json, seed run directories, the completion marker
# --------------------------------------------------------------------------------------------


def point_dir(sweep_dir, point: Point) -> Path:
    return Path(sweep_dir) / POINTS_DIR / point.hash


def seed_dir_name(seed: int) -> str:
    return f"seed-{int(seed)}"


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()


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
    from .io import _atomic_write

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
    _atomic_write(f, _json_bytes(_point_json(point)))


def _output_files(run_dir: Path) -> list[str]:
    """Output files of a run directory, as sorted relative POSIX paths (not figures, not the
    lock, not temporary files)."""
    from .io import CKPT_DIR, EVENTS_CSV, GAMMA_FILE, MANIFEST, SNAP_DIR

    out = [n for n in (MANIFEST, GAMMA_FILE, EVENTS_CSV) if (run_dir / n).is_file()]
    for sub in (CKPT_DIR, SNAP_DIR):
        d = run_dir / sub
        if d.is_dir():
            out += [f"{sub}/{f.name}" for f in d.iterdir() if f.name.endswith(".npz")]
    return sorted(out)


def _file_sha(f: Path) -> str:
    h = hashlib.sha256()
    with open(f, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _expect(params: dict) -> dict:
    """The settings of a seed's run directory that must equal the point's."""
    from .io import RUN_OPTIONS

    keys = ("nx", "ny", "K", "G", "dgamma", "nu", "b", "dp", *RUN_OPTIONS)
    return {k: params[k] for k in keys}


def verify_seed_dir(run_dir, params: dict, seed: int) -> tuple[bool, str | None]:
    """Whether ``run_dir`` holds a finished run of this point and seed whose files all verify:
    manifest status ``finished``, its newest checkpoint is the one named in the manifest and
    passes its SHA-256, every snapshot it lists passes its SHA-256, gamma.npy matches the
    manifest's SHA-256, and events.csv is byte-equal to the event table of that checkpoint.
    Returns ``(ok, reason it is not)``; raises :class:`jaxcrack.io.RunDirError` when the
    directory holds a run with other parameters or another seed."""
    from . import io as jio

    run_dir = Path(run_dir)
    try:
        m = jio.read_manifest(run_dir)
    except jio.RunDirError as exc:
        return False, str(exc)
    src = (m.get("gamma") or {}).get("source") or {}
    if src.get("seed") != seed:
        raise jio.RunDirError(f"{run_dir} holds the run of seed {src.get('seed')!r}, not {seed}")
    jio.check_expected(run_dir, m, _expect(params))
    if m.get("status") != "finished":
        return False, f"status {m.get('status')}"
    ckpts = jio.list_checkpoints(run_dir)
    if not ckpts or f"{jio.CKPT_DIR}/{ckpts[-1][1].name}" != m.get("latest_checkpoint"):
        return False, "the newest checkpoint is not the one in run.json"
    try:
        arrays = jio.read_checkpoint(ckpts[-1][1], m)
        for k in arrays["snapshot_events"]:
            jio._read_snapshot(jio._snapshot_file(run_dir, int(k)), m)
        gamma_ok = _file_sha(run_dir / jio.GAMMA_FILE) == m["gamma"]["sha256"]
        events = (run_dir / jio.EVENTS_CSV).read_bytes()
    except (jio.CheckpointError, OSError) as exc:
        return False, str(exc)
    if not gamma_ok:
        return False, "gamma.npy fails its SHA-256"
    cols = jio._resume_point_from(arrays, []).columns
    p = m["params"]
    if events != jio._csv_bytes(cols, float(p["dp"]), float(p["dgamma"])):
        return False, "events.csv differs from the event table of the final checkpoint"
    return True, None


def _marker_body(point: Point, seeds_info: dict) -> dict:
    from . import __version__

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
    from . import io as jio

    info = {}
    for s in point.seeds:
        rd = pdir / seed_dir_name(s)
        ok, why = verify_seed_dir(rd, point.params, s)
        if not ok:
            raise RuntimeError(f"seed {s} of point {point.index} does not verify: {why}")
        m = jio.read_manifest(rd)
        info[str(s)] = {
            "dir": seed_dir_name(s),
            "n_events": int(m["n_events"]),
            "stop_reason": m["stop_reason"],
            "wall_time_s": float(m.get("wall_time_s", 0.0)),
            "files": {name: _file_sha(rd / name) for name in _output_files(rd)},
        }
    body = _marker_body(point, info)
    body["completed"] = jio._now()
    body["marker_sha256"] = _marker_sha(body)
    jio._atomic_write(pdir / MARKER, _json_bytes(body))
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
                if _file_sha(rd / name) != sha:
                    return "invalid", f"seed {s}: {name} fails its SHA-256"
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        return "invalid", f"unreadable marker ({type(exc).__name__}: {exc})"
    return "complete", None


# --------------------------------------------------------------------------------------------
# Running: one seed (the unit of work of a dask task), one point, a whole sweep
# --------------------------------------------------------------------------------------------


def worker_env() -> dict:
    """Environment of a worker process: x64 on, and one thread for XLA and the BLAS libraries,
    so that n single-threaded workers on n cores do not oversubscribe them."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        flags = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
    return {
        "JAX_ENABLE_X64": "1",
        "XLA_FLAGS": flags,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }


def _setup_jax():
    import jax

    jax.config.update("jax_enable_x64", True)


def run_seed(
    pdir,
    params: dict,
    seed: int,
    cadence: dict,
    *,
    label: str | None = None,
    should_stop=None,
    callbacks=None,
) -> dict:
    """Bring the run directory of one seed of a point to ``finished`` (idempotent).

    A finished directory whose files verify (:func:`verify_seed_dir`) is left untouched, an
    unfinished one is continued from its newest valid checkpoint (:func:`jaxcrack.io.resume_dir`
    rewrites events.csv from that checkpoint, so a retry never appends an event twice), a
    missing one is started. This is the function dask runs in a worker process; it turns on
    float64 itself. Returns ``{"seed", "status", "n_events", "error"}`` with status
    ``skipped``, ``finished``, ``failed`` or ``interrupted``.
    """
    _setup_jax()
    from . import io as jio
    from .cli import _model_inputs, _sim_options

    run_dir = Path(pdir) / seed_dir_name(seed)
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            if (run_dir / jio.MANIFEST).exists():
                ok, _ = verify_seed_dir(run_dir, params, seed)
                if ok:
                    m = jio.read_manifest(run_dir)
                    return {"seed": seed, "status": "skipped", "n_events": m["n_events"]}
                outcome = jio.resume_dir(
                    run_dir,
                    expect=_expect(params),
                    should_stop=should_stop,
                    callbacks=callbacks,
                )
            else:
                opts = {**params, "seed": seed, "gamma_file": None}
                lattice, prm, gamma, source = _model_inputs(opts)
                outcome = jio.simulate_to_dir(
                    run_dir,
                    lattice,
                    gamma,
                    prm,
                    gamma_source=source,
                    **_sim_options(opts),
                    **cadence,
                    label=label,
                    should_stop=should_stop,
                    callbacks=callbacks,
                )
            break
        except jio.RunDirError as exc:
            # An earlier attempt of this task may still hold the lock while its worker dies.
            if "in use by another" in str(exc) and time.monotonic() < deadline:
                time.sleep(0.5)
                continue
            raise
    return {
        "seed": seed,
        "status": outcome.status,
        "n_events": int(outcome.result.n_events),
        "error": outcome.error,
    }


@dataclasses.dataclass
class SweepReport:
    """Counts of a sweep execution: points ``complete`` now (``skipped`` of them were complete
    before), ``failed`` (index -> reason)."""

    n_points: int = 0
    complete: int = 0
    skipped: int = 0
    failed: dict = dataclasses.field(default_factory=dict)
    interrupted: bool = False


def write_listing(sweep_dir, spec: SweepSpec) -> None:
    """Create the sweep directory and write ``sweep.json`` (the points in order, with their
    hashes and canonical parameters, and the spec text), unless it already holds exactly that."""
    from .io import _atomic_write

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
    data = _json_bytes(listing)
    f = sweep_dir / SWEEP_JSON
    if not (f.is_file() and f.read_bytes() == data):
        try:
            _atomic_write(f, data)
        except FileNotFoundError:
            # job-array tasks on other nodes may write the same listing at the same moment
            # (and, with equal pids, the same temporary name); theirs is as good as ours
            if not (f.is_file() and f.read_bytes() == data):
                raise


def prepare(sweep_dir, spec: SweepSpec) -> tuple[list[Point], list[Point], dict]:
    """:func:`write_listing`, write each missing point.json, and sort the points into
    ``(complete, pending, reasons)``; ``reasons`` maps the index of a pending point whose marker
    does not verify to why."""
    write_listing(sweep_dir, spec)
    complete, pending, reasons = [], [], {}
    for p in spec.points:
        pdir = point_dir(sweep_dir, p)
        ensure_point_json(pdir, p)
        state, why = marker_state(pdir, p)
        if state == "complete":
            complete.append(p)
        else:
            pending.append(p)
            if state == "invalid":
                reasons[p.index] = why
    return complete, pending, reasons


def run_point(
    sweep_dir, spec: SweepSpec, index: int, *, log=print, should_stop=None, callbacks=None
) -> str:
    """Run point ``index`` of ``spec`` in this process, seed after seed (``--point-index``, for
    job arrays). ``should_stop`` and ``callbacks`` go to each run (see
    :func:`jaxcrack.io.simulate_to_dir`). Returns ``"skipped"`` (already complete),
    ``"complete"``, ``"failed"`` or ``"interrupted"``."""
    if not 0 <= index < len(spec.points):
        raise SpecError(
            f"point index {index} is out of range: {spec.source} has {len(spec.points)} points "
            f"(0 .. {len(spec.points) - 1})"
        )
    p = spec.points[index]
    pdir = point_dir(sweep_dir, p)
    ensure_point_json(pdir, p)
    state, why = marker_state(pdir, p)
    if state == "complete":
        log(f"point {index} [{p.hash}] is complete; skipped")
        return "skipped"
    if state == "invalid":
        log(f"point {index} [{p.hash}]: marker does not verify ({why}); redoing the point")
    for s in p.seeds:
        log(f"point {index} [{p.hash}] seed {s} -> {pdir / seed_dir_name(s)}")
        r = run_seed(
            pdir,
            p.params,
            s,
            spec.cadence,
            label=f"sweep:{p.hash}",
            should_stop=should_stop,
            callbacks=callbacks,
        )
        if r["status"] not in ("finished", "skipped"):
            log(f"point {index} [{p.hash}] seed {s}: {r['status']} {r.get('error') or ''}".rstrip())
            return r["status"]
    write_marker(pdir, p)
    log(f"point {index} [{p.hash}] complete: {p.describe()}")
    return "complete"


def default_workers() -> int:
    """Worker processes of the default LocalCluster: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def run_sweep(
    sweep_dir,
    spec: SweepSpec,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    retries: int = 1,
    progress: bool = False,
    log=print,
) -> SweepReport:
    """Run every incomplete point of ``spec`` on dask.distributed, one task per seed.

    ``scheduler``: address of a running scheduler (``Client(address)``); otherwise a
    ``LocalCluster`` of ``workers`` (default: the usable cores, at most the number of tasks)
    single-threaded worker processes with :func:`worker_env`. ``retries``: dask retries of a task
    that raised (a retry resumes the run directory, see :func:`run_seed`); a task lost with its
    worker is rescheduled by dask the same way. The completion marker of a point is written by
    this (driver) process once all its seeds have finished, so the sweep directory must be on a
    file system shared with the workers.
    """
    import logging

    sweep_dir = Path(sweep_dir)
    complete, pending, reasons = prepare(sweep_dir, spec)
    rep = SweepReport(n_points=len(spec.points), complete=len(complete), skipped=len(complete))
    for i, why in reasons.items():
        log(f"point {i}: marker does not verify ({why}); redoing the point")
    tasks = [(p, s) for p in pending for s in p.seeds]
    if not tasks:
        return rep
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="60s")
    else:
        n = min(workers or default_workers(), len(tasks))
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
            env=worker_env(),
        )
        client = Client(cluster)
    bar = None
    try:
        log(
            f"jaxcrack sweep: {len(pending)} point(s) to run ({len(tasks)} seed runs), "
            f"{len(complete)} already complete; dask scheduler {client.scheduler.address}"
        )
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(tasks), unit="run", desc="jaxcrack sweep", file=sys.stderr)
        futures = {}
        for p, s in tasks:
            pdir = point_dir(sweep_dir, p)
            fut = client.submit(
                run_seed,
                str(pdir),
                p.params,
                s,
                spec.cadence,
                label=f"sweep:{p.hash}",
                key=f"jaxcrack-seed-{p.hash}-{s}-{uuid.uuid4().hex[:8]}",
                retries=retries,
                pure=False,
            )
            futures[fut] = (p, s)
        left = {p.index: len(p.seeds) for p in pending}
        bad = {}
        for fut in as_completed(futures):
            p, s = futures[fut]
            try:
                r = fut.result()
                if r["status"] not in ("finished", "skipped"):
                    bad.setdefault(p.index, f"seed {s} {r['status']}: {r.get('error')}")
            except Exception as exc:  # the task raised after its retries, or its worker died
                bad.setdefault(p.index, f"seed {s}: {type(exc).__name__}: {exc}")
            if bar is not None:
                bar.update(1)
            left[p.index] -= 1
            if left[p.index]:
                continue
            if p.index in bad:
                rep.failed[p.index] = bad[p.index]
                log(f"point {p.index} [{p.hash}] FAILED: {bad[p.index]}")
                continue
            try:
                write_marker(point_dir(sweep_dir, p), p)
            except Exception as exc:
                rep.failed[p.index] = f"{type(exc).__name__}: {exc}"
                log(f"point {p.index} [{p.hash}] FAILED: {exc}")
                continue
            rep.complete += 1
            msg = f"point {p.index} [{p.hash}] complete: {p.describe()}"
            if bar is not None:
                bar.write(msg, file=sys.stdout)
            else:
                log(msg)
    finally:
        if bar is not None:
            bar.close()
        client.close()
        if cluster is not None:
            cluster.close()
    return rep


# --------------------------------------------------------------------------------------------
# Summary: one CSV row per point, and the alpha' figures (paper, Figs. 6 and 7)
# --------------------------------------------------------------------------------------------

SUMMARY_COLUMNS = (
    "index",
    "hash",
    "status",
    "nx",
    "ny",
    "K",
    "G",
    "dgamma",
    "nu",
    "b",
    "dp",
    "stop_depth",
    "stop_dry_fraction",
    "max_events",
    "p_max",
    "solver",
    "gtol",
    "seeds",
    "n_seeds",
    "n_finished",
    "Gamma",
    "p_onset",
    "p_first_flip",
    "alpha_prime",
    "alpha_prime_err",
    "alpha_prime_points",
    "dry_fraction",
    "dry_fraction_std",
    "events",
    "events_per_seed",
    "run_time_s",
    "stop_reasons",
)


def seed_averaged_delta_x(results) -> tuple:
    """``(X0, DX)`` with ``X_1`` averaged over the runs at equal ``X_0`` (the paper's average
    over eight simulations), each run contributing its first event at that ``X_0``; the same
    averaging as :func:`jaxcrack.plot.plot_delta_x`."""
    import numpy as np

    from .observables import delta_x
    from .plot import _first_per_x0

    tables = [
        _first_per_x0(np.asarray(r.observables.X_0), np.asarray(r.observables.X_1))
        for r in results
        if r.n_events
    ]
    if not tables:
        return np.zeros(0), np.zeros(0)
    keys = sorted(set().union(*tables))
    X0 = np.array(keys, dtype=np.float64)
    X1 = np.array([np.mean([t[k] for t in tables if k in t]) for k in keys], dtype=np.float64)
    return X0, np.asarray(delta_x(X0, X1), dtype=np.float64)


def point_row(pdir, point: Point | None = None, *, x0_max: float = 1.0) -> dict:
    """The summary row of one point directory (see :data:`SUMMARY_COLUMNS`).

    Gamma and p_onset are the closed forms (eq. Gamma, onset with gamma_min = 1 - dgamma);
    p_first_flip is the pressure of the first flip averaged over the seeds; alpha' is fitted on
    ``0 < X_0 < x0_max`` to the seed-averaged Delta X (err: standard error of the slope, nan
    with two points; both nan when fewer than two points fall in the window); dry_fraction is
    the mean (and std) of the final dry fraction; events the total number of flips of all seeds;
    run_time_s the summed compute time of the seeds (from their manifests).
    """
    import warnings

    import numpy as np

    from . import analytic
    from . import io as jio
    from .observables import alpha_prime

    pdir = Path(pdir)
    info = json.loads((pdir / POINT_JSON).read_text())
    params = info["params"]
    if point is None:
        point = Point(-1, params, info["hash"])
    status, _ = marker_state(pdir, point)
    results, walls, reasons, statuses = [], [], [], []
    for s in params["seeds"]:
        rd = pdir / seed_dir_name(s)
        if not (rd / jio.MANIFEST).is_file():
            continue
        try:
            m = jio.read_manifest(rd)
            res = jio.load_run(rd)
        except (jio.RunDirError, OSError):
            continue
        results.append(res)
        walls.append(float(m.get("wall_time_s", 0.0)))
        reasons.append(str(m.get("stop_reason")))
        statuses.append(m.get("status"))
    K, G, dg, nu = params["K"], params["G"], params["dgamma"], params["nu"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p_on = float(analytic.onset_pressure(K, G, dg, nu))
        gam = float(analytic.gamma_parameter(K, G, dg, p=p_on, nu=nu))
    X0, DX = seed_averaged_delta_x(results)
    try:
        a, err = alpha_prime(X0, DX, x0_max=x0_max)
    except ValueError:
        a, err = float("nan"), float("nan")
    n_fit = int(np.sum((X0 > 0) & (X0 < x0_max) & (DX > 0)))
    firsts = [float(r.events.p[0]) for r in results if r.n_events]
    dry = [float(r.observables.dry_fraction[-1]) if r.n_events else 0.0 for r in results]
    n_ev = [int(r.n_events) for r in results]
    row = {
        "index": "" if point.index < 0 else point.index,
        "hash": info["hash"],
        "status": status if status == "complete" else ("partial" if results else "missing"),
        **{k: params[k] for k in SUMMARY_COLUMNS if k in params and k != "seeds"},
        "seeds": _seeds_text(params["seeds"]),
        "n_seeds": len(params["seeds"]),
        "n_finished": statuses.count("finished"),
        "Gamma": gam,
        "p_onset": p_on,
        "p_first_flip": float(np.mean(firsts)) if firsts else float("nan"),
        "alpha_prime": a,
        "alpha_prime_err": err,
        "alpha_prime_points": n_fit,
        "dry_fraction": float(np.mean(dry)) if dry else float("nan"),
        "dry_fraction_std": float(np.std(dry)) if dry else float("nan"),
        "events": int(sum(n_ev)),
        "events_per_seed": float(np.mean(n_ev)) if n_ev else float("nan"),
        "run_time_s": float(sum(walls)),
        "stop_reasons": ";".join(sorted(set(reasons))),
    }
    return row


def _csv_text(rows) -> str:
    import csv
    import io as _io

    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for r in rows:
        out = []
        for c in SUMMARY_COLUMNS:
            v = r.get(c)
            out.append("" if v is None else repr(v) if isinstance(v, float) else v)
        w.writerow(out)
    return buf.getvalue()


def _alpha_figure(rows, xkey, xlabel, title):
    import numpy as np

    from .plot import _new_axes

    fig, ax = _new_axes((5.6, 4.4))
    groups = {}
    for r in rows:
        x = r[xkey]
        if not (np.isfinite(x) and x > 0 and np.isfinite(r["alpha_prime"])):
            continue
        key = (r["K"], r["dgamma"])
        groups.setdefault(key, []).append((x, r["alpha_prime"], r["alpha_prime_err"]))
    for K, dg in sorted(groups):
        pts = sorted(groups[K, dg])
        x, y, e = (np.array(c, dtype=np.float64) for c in zip(*pts, strict=True))
        e = np.where(np.isfinite(e), e, 0.0)
        ax.errorbar(
            x,
            y,
            yerr=e,
            fmt="o-",
            ms=4,
            capsize=2,
            label=rf"$\tilde K$ = {K:g}, $\Delta\gamma$ = {dg:g}",
        )
    if groups:
        ax.set_xscale("log")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no point with a fitted alpha'", ha="center", transform=ax.transAxes)
    for level in (0.5, 1.0):  # conventional IP and crack-like invasion (paper, Sec. V B)
        ax.axhline(level, color="0.6", ls=":", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(r"$\alpha'$")
    ax.set_title(title, fontsize=10)
    return fig


def _listed_points(sweep_dir: Path) -> list[Point]:
    f = sweep_dir / SWEEP_JSON
    if not f.is_file():
        return []
    try:
        listing = json.loads(f.read_text())
        return [Point(int(p["index"]), p["params"], p["hash"]) for p in listing["points"]]
    except (ValueError, KeyError, TypeError):
        return []


def summarize(sweep_dir, *, out=None, x0_max: float | None = None, formats=("png", "pdf")):
    """Write ``summary.csv`` (one row per point directory, :data:`SUMMARY_COLUMNS`; the points of
    sweep.json first, in its order, then any other point directories) and the figures
    ``alpha_vs_inverse_G`` (Fig. 6 style, alpha' against 1/G) and ``alpha_vs_Gamma`` (Fig. 7
    style) into ``out`` (default ``SWEEP_DIR``; figures in ``out/figures``).

    Returns ``(csv_path, figure_paths, rows)``.
    """
    from .io import _atomic_write
    from .plot import save_figure

    sweep_dir = Path(sweep_dir)
    if not (sweep_dir / POINTS_DIR).is_dir():
        raise SpecError(f"{sweep_dir} is not a sweep directory (no {POINTS_DIR}/)")
    if x0_max is None:
        try:
            x0_max = float(json.loads((sweep_dir / SWEEP_JSON).read_text())["x0_max"])
        except (OSError, ValueError, KeyError):
            x0_max = 1.0
    listed = _listed_points(sweep_dir)
    by_hash = {p.hash: p for p in listed}
    dirs = [d for d in sorted((sweep_dir / POINTS_DIR).iterdir()) if (d / POINT_JSON).is_file()]
    order = {p.hash: i for i, p in enumerate(listed)}
    dirs.sort(key=lambda d: (order.get(d.name, len(order)), d.name))
    if not dirs:
        raise SpecError(f"{sweep_dir} holds no points yet")
    rows = [point_row(d, by_hash.get(d.name), x0_max=x0_max) for d in dirs]
    out = Path(out) if out else sweep_dir
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "summary.csv"
    _atomic_write(csv_path, _csv_text(rows).encode())
    for r in rows:
        r["1/G"] = 1.0 / r["G"] if r["G"] > 0 else float("nan")
    figs = []
    fig = _alpha_figure(rows, "1/G", r"$1/\tilde G$", r"$\alpha'$ against $1/G$ (cf. Fig. 6)")
    figs += save_figure(fig, out / "figures" / "alpha_vs_inverse_G", formats)
    fig = _alpha_figure(rows, "Gamma", r"$\Gamma$", r"$\alpha'$ against $\Gamma$ (cf. Fig. 7)")
    figs += save_figure(fig, out / "figures" / "alpha_vs_Gamma", formats)
    return csv_path, figs, rows
