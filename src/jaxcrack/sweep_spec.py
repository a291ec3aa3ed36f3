"""Sweep specifications: the TOML grid or list of points, validated and hashed (nothing runs).

A sweep file has the tables ``[sweep]`` (``out``, ``x0_max``), ``[base]`` (settings shared by
every point, and the checkpoint cadence), ``[grid]`` (a Cartesian product of values) and
``[[points]]`` (explicit points); :func:`load_spec` / :func:`spec_from_dict` expand them into
the :class:`Point` list of a :class:`SweepSpec`. The keys of a point are the settings of
``jaxcrack run`` (:data:`jaxcrack.config.RUN_KEYS`), typed and validated by the package's own
constructors and checks.

**Hash.** A point's hash is the first 16 hex digits of the SHA-256 of its canonical parameters
as JSON with sorted keys and no whitespace (:func:`canonical_json`, :func:`point_hash`): floats
as ``float`` (JSON writes ``repr(float(x))``), ints as ints, defaults filled in (``dp`` resolved
to ``dgamma/500`` by :class:`jaxcrack.Params`, ``snapshot_every`` resolved as ``jaxcrack run``
does), seeds sorted. It does not depend on the order of keys in the TOML file, on how a number
is spelled (``1e4`` or ``10000``), or on the checkpoint cadence (which does not change results).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from pathlib import Path

from .config import (
    CADENCE_KEYS,
    DEFAULTS,
    NONE,
    RUN_KEYS,
    config_value,
    default_snapshot_every,
)
from .disorder import SEED_MAX
from .options import stored_options
from .runloop import check_cadence

__all__ = [
    "SpecError",
    "Point",
    "SweepSpec",
    "POINT_FORMAT",
    "FORMAT_VERSION",
    "CADENCE_KEYS",
    "point_keys",
    "parse_seeds",
    "seeds_text",
    "canonical_json",
    "point_hash",
    "spec_from_dict",
    "load_spec",
]

POINT_FORMAT = "jaxcrack-sweep-point"
MAX_SEEDS = 1_000_000  # seeds of one ensemble (a range is listed whole)
FORMAT_VERSION = 1
HASH_CHARS = 16
TABLES = ("sweep", "base", "grid", "points")
SWEEP_KEYS = {"out": str, "x0_max": float}
# CADENCE_KEYS (jaxcrack.config): the checkpoint cadence is allowed in [base] only and not
# hashed (it does not change the results of a run).


def point_keys() -> tuple[str, ...]:
    """Keys of a point: every `jaxcrack run` option except out, seed, gamma_file and the
    checkpoint cadence, plus ``seeds`` (the ensemble) and ``size`` (sets nx = ny)."""
    skip = {"out", "seed", "gamma_file", *CADENCE_KEYS}
    return tuple(k for k in RUN_KEYS if k not in skip) + ("seeds", "size")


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
            f"nu={p['nu']:g} seeds={seeds_text(p['seeds'])}"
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


def seeds_text(seeds) -> str:
    """Seeds as the shortest text :func:`parse_seeds` reads back (``0:8`` or ``1,3``)."""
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
            if max(parts[:2]) > SEED_MAX + 1:
                raise SpecError(
                    f"{where}: seeds must be <= 2**63 - 1 = {SEED_MAX} (the largest seed "
                    f"jax.random.key accepts); got {value!r}"
                )
            rng = range(*parts)
            if len(rng) > MAX_SEEDS:
                raise SpecError(
                    f"{where} range {text!r} holds {len(rng)} seeds; at most {MAX_SEEDS} are "
                    "allowed in one ensemble"
                )
            out = list(rng)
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
    if any(s > SEED_MAX for s in out):
        raise SpecError(
            f"{where}: seeds must be <= 2**63 - 1 = {SEED_MAX} (the largest seed "
            f"jax.random.key accepts); got {max(out)}"
        )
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
        try:
            v = config_value(key, value)
        except ValueError as exc:
            raise SpecError(f"{where}: {exc}") from None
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
    from .invasion import validate_model
    from .lattice import TriangularLattice, check_run_memory
    from .options import RunOptions
    from .params import Params

    o = dict(opts)
    try:
        check_run_memory(o["nx"], o["ny"])
        lattice = TriangularLattice(o["nx"], o["ny"])
        with warnings.catch_warnings():
            # a negative Poisson ratio is allowed; the run itself repeats the warning
            warnings.simplefilter("ignore")
            params = Params(o["K"], o["G"], o["dgamma"], nu=o["nu"], b=o["b"], dp=o["dp"])
        if o["snapshot_every"] is None:
            o["snapshot_every"] = default_snapshot_every(o["nx"], o["stop_depth"], o["max_events"])
        validate_model(lattice, params)
        RunOptions.from_dict(o)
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
    # So the hashes of points made before an option of OMITTED_AT_DEFAULT existed hold.
    canon = stored_options(canon)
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
        check_cadence(**cadence)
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
        for layer, table in ((base, "[base]"), (combo, origin)):
            if "size" in layer:
                if "nx" in layer or "ny" in layer:
                    raise SpecError(f"{source}: {table}: give size or nx/ny, not both")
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
        text = Path(file).read_bytes().decode("utf-8")
    except OSError as exc:
        raise SpecError(f"sweep file {file} cannot be read: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise SpecError(f"sweep file {file} is not UTF-8 text (TOML must be): {exc}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"sweep file {file} is not valid TOML: {exc}") from exc
    return spec_from_dict(raw, source=str(file), text=text)
