"""Shared helpers of the reproduction scripts (issue #6, "Reproduction of the paper").

Each ``figN_*.py`` script reproduces one figure of S. Kitsunezaki, PRE 87, 052805 (2013) at one
of three scales:

- ``small``: sizes that run on a 2-core CPU in well under an hour for the whole set;
- ``paper``: the paper's sizes and seed counts (80x80 for Figs. 2-4, 40x40 with 8 seeds for
  Figs. 5-7, 100 seeds for Fig. 8);
- ``smoke`` (hidden): tiny sizes for the tests.

Every script writes ``<out>/<name>.png`` and ``<out>/<name>.json`` (the measured numbers); the
default ``<out>`` is ``docs/reproduction`` and, at ``--scale paper``, ``docs/reproduction/paper``.
Figures that share runs (Fig. 3 and 4 share one panel; Figs. 5, 6 and 7 share one parameter
sweep) compute them once, from one of two run stores (``--store``):

- ``pickle`` (default at ``small`` and ``smoke``): each finished run pickled under
  ``<out>/.cache/`` (not committed);
- ``rundir`` (default at ``paper``): each run is a resumable jaxcrack run directory under
  ``<out>/.runs/<key>/`` (not committed; checkpoints every 50 events or 5 minutes), and after
  every checkpoint it is packed into ``<out>/runs/<key>.tar.xz`` (committed): the manifest,
  gamma, events.csv, the newest checkpoint and the snapshots the figure uses. A fresh clone
  unpacks the pack and continues the run from its checkpoint (or, when it is finished, loads
  it), so a run interrupted on one machine goes on on another and nothing finished is
  recomputed. SIGTERM or SIGINT stop a run at the next event boundary with a checkpoint and a
  pack (:class:`Interrupted`).

Moments ``X_0``, ``X_1`` are the area-weighted ones of :mod:`jaxcrack.observables` (``X_0`` is the
mean dry depth in cell edges), so ``alpha'`` is fitted on ``X_0 < 1`` with that convention.
"""

from __future__ import annotations

import argparse
import hashlib
import heapq
import json
import math
import os
import pickle
import platform
import shutil
import signal
import sys
import tarfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

from jaxcrack._checks import setup_process  # noqa: E402

setup_process()  # float64, and no CPU async dispatch (host callbacks; jaxcrack._checks)

import numpy as np  # noqa: E402

import jaxcrack as jc  # noqa: E402

SCALES = ("small", "paper", "smoke")
STORES = ("pickle", "rundir")
DEFAULT_OUT = Path(__file__).resolve().parents[2] / "docs" / "reproduction"
DPI = 110
# The paper-scale runs use the faster current-stiffness solver (docs/benchmarks.md, issue 11);
# the small-scale figures were made with the default "auto" and keep it (and their cache keys).
SOLVER = {"paper": "auto-current"}


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def parser(description: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument(
        "--scale",
        choices=SCALES,
        default="small",
        metavar="{small,paper}",
        help="small: CPU-sized lattices and seed counts (default); paper: the paper's sizes",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"output folder for the PNG and JSON files (default {DEFAULT_OUT}, and its "
        "subfolder paper/ at --scale paper)",
    )
    ap.add_argument(
        "--store",
        choices=STORES,
        default=None,
        help="how runs are kept: pickle (a cache of finished runs; default at small) or rundir "
        "(resumable run directories, packed into <out>/runs/ for git; default at paper)",
    )
    ap.add_argument("--no-cache", action="store_true", help="recompute runs found in the cache")
    ap.add_argument(
        "--workers",
        type=int,
        default=1,
        help="with --store rundir, compute a figure's many runs (Figs. 5-7) on a dask "
        "LocalCluster of this many single-threaded worker processes (default 1: in this process)",
    )
    ap.add_argument(
        "--draw-unfinished",
        action="store_true",
        help="with --store rundir, compute nothing: draw every run as far as its store holds "
        "it (a provisional figure; its JSON lists the unfinished runs)",
    )
    ap.add_argument(
        "--tunable",
        action="append",
        default=None,
        metavar="NAME=VALUE",
        help="with --store rundir, a relaxation tunable (jaxcrack.options.RELAX_TUNABLES) for "
        "the runs this call computes in its own process; recorded per session in each run's "
        "run.json, not in its key, and carried on when the run is resumed (repeatable)",
    )
    ap.add_argument(
        "--keep-checkpoints",
        type=int,
        default=None,
        metavar="N",
        help="with --store rundir, keep the newest N (>= 2) local checkpoints of each run this "
        "call computes in its own process, so that hard relaxations can be replayed (the pack "
        "keeps one)",
    )
    ap.add_argument(
        "--stop",
        action="append",
        default=None,
        metavar="NAME=VALUE",
        help="with --store rundir, move a stop condition (jaxcrack.options.STOP_OPTION_NAMES: "
        "max_events, stop_dry_fraction, stop_depth, p_max; 'none' switches one of the first "
        "three off and sets p_max back to its default) of the runs this call finds finished: a "
        "run goes on from its last event where the condition that ended it is moved, the "
        "others are left as they are (an unfinished run first finishes with its own stops); "
        "the run keeps its key, and its run.json records the moved stops (repeatable)",
    )
    ap.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show progress bars (default: when stderr is a terminal)",
    )
    return ap


def resolve(args: argparse.Namespace) -> argparse.Namespace:
    """Fill in the scale-dependent defaults of ``--out`` and ``--store``."""
    if args.out is None:
        args.out = DEFAULT_OUT / "paper" if args.scale == "paper" else DEFAULT_OUT
    args.out = Path(args.out)
    if args.store is None:
        args.store = "rundir" if args.scale == "paper" else "pickle"
    if not (isinstance(args.workers, int) and args.workers >= 1):
        raise SystemExit(f"--workers must be an integer >= 1, got {args.workers!r}")
    if getattr(args, "draw_unfinished", False) and getattr(args, "no_cache", False):
        raise SystemExit("--draw-unfinished draws the stored runs; it cannot go with --no-cache")
    if getattr(args, "draw_unfinished", False) and args.store != "rundir":
        raise SystemExit(
            "--draw-unfinished needs --store rundir (the pickle store keeps only finished runs)"
        )
    from jaxcrack.options import RunOptions, parse_stop, parse_tunables

    try:
        args.tunables = tunables = parse_tunables(getattr(args, "tunable", None))
    except ValueError as exc:
        raise SystemExit(f"--tunable: {exc}") from None
    try:
        args.stops = stops = dict(parse_stop(t) for t in getattr(args, "stop", None) or ())
        RunOptions(**{k: v for k, v in stops.items() if v is not None})  # the valid ranges
    except ValueError as exc:
        raise SystemExit(f"--stop: {exc}") from None
    if stops and getattr(args, "draw_unfinished", False):
        raise SystemExit("--draw-unfinished computes nothing; it cannot go with --stop")
    keep = getattr(args, "keep_checkpoints", None)
    if (tunables or stops or keep is not None) and args.store != "rundir":
        raise SystemExit("--tunable, --stop and --keep-checkpoints need --store rundir")
    if keep is not None and keep < 2:
        raise SystemExit(f"--keep-checkpoints must be an integer >= 2, got {keep}")
    # --draw-unfinished: key -> {"events", "stop_reason"} of each run this call draws before it
    # finished (per call, so that run_all's later figures are not stamped by an earlier one)
    args.unfinished = {}
    return args


def parse(description: str, argv=None) -> argparse.Namespace:
    args = resolve(parser(description).parse_args(argv))
    if args.progress is None:
        args.progress = sys.stderr.isatty()
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def bar(iterable, args, **kw):
    """A tqdm bar when progress is on, the plain iterable otherwise."""
    if not args.progress:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, dynamic_ncols=True, **kw)


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None  # strict JSON has no NaN/inf
    if isinstance(v, Path):
        return str(v)
    return v


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "jaxcrack": jc.__version__,
        "python": platform.python_version(),
    }


def write_json(args, name: str, data: dict, t0: float) -> Path:
    data = dict(data)
    data["figure"] = name
    data["scale"] = args.scale
    data["wall_s"] = time.time() - t0
    data["machine"] = machine()
    if getattr(args, "unfinished", None):
        # --draw-unfinished: the figure is provisional; these runs are drawn as far as they got.
        data["unfinished_runs"] = dict(args.unfinished)
    path = args.out / f"{name}.json"
    path.write_text(json.dumps(_jsonable(data), indent=1, allow_nan=False) + "\n")
    return path


def write_png(args, name: str, fig, max_bytes: int = 280_000) -> Path:
    """Save ``fig`` at ``DPI``. Snapshot grids (thousands of shaded triangles) can exceed
    ``max_bytes``; those are stored with a 64-colour palette, at a lower resolution if needed."""
    import io

    path = args.out / f"{name}.png"
    if getattr(args, "unfinished", None):
        fig.text(
            0.005,
            0.005,
            f"PROVISIONAL: {len(args.unfinished)} run(s) unfinished (--draw-unfinished)",
            ha="left",
            va="bottom",
            fontsize=8,
            color="tab:red",
        )
    for dpi in (DPI, 95, 80, 65):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi)
        data = buf.getvalue()
        if len(data) <= max_bytes:
            break
        from PIL import Image

        buf.seek(0)
        img = Image.open(buf).convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT)
        out = io.BytesIO()
        img.save(out, format="PNG", optimize=True)
        data = out.getvalue()
        if len(data) <= max_bytes:
            break
    path.write_bytes(data)
    return path


def figure(figsize, **kw):
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained", **kw)


# --------------------------------------------------------------------------------------------
# Runs (cached)
# --------------------------------------------------------------------------------------------


def _key(d: dict) -> str:
    return hashlib.sha1(json.dumps(_jsonable(d), sort_keys=True).encode()).hexdigest()[:16]


def run(args, *, n, K, G, dgamma, seed=0, snapshot_every=None, keep_snapshots=None, **stops):
    """One :func:`jaxcrack.simulate` run on an ``n x n`` lattice, kept in the run store
    ``args.store`` (see the module docstring).

    Non-convergence is warned by the library; here the warnings are counted (not printed) and
    kept on the result as ``result.n_warnings``; ``result.wall_s`` is the run's wall time (0 when
    it came from the pickle cache, then ``result.cached`` is True; in a run directory it is the
    compute time of all its sessions, and ``result.cached`` says that this call computed
    nothing). ``keep_snapshots(snaps)`` (``snaps``: ``[(event, p), ...]``) names the events
    whose snapshots go into the committed pack of a run directory (default: none; the final
    state is always in the pack's checkpoint).
    """
    spec = _spec(
        args, n=n, K=K, G=G, dgamma=dgamma, seed=seed, snapshot_every=snapshot_every, **stops
    )
    if getattr(args, "store", "pickle") == "rundir":
        return _run_dir(args, spec, keep_snapshots)
    return _run_pickled(args, spec)


def prefetch(args, kwargs_list) -> None:
    """With ``--store rundir`` and ``--workers`` > 1, compute the unfinished runs of
    ``kwargs_list`` (keywords of :func:`run`) in parallel on a dask LocalCluster, so that the
    :func:`run` calls that follow load them; otherwise nothing (each :func:`run` computes its
    own)."""
    if getattr(args, "draw_unfinished", False):
        return
    if getattr(args, "store", "pickle") == "rundir" and getattr(args, "workers", 1) > 1:
        _prefetch(args, [(_spec(args, **kw), kw.get("keep_snapshots")) for kw in kwargs_list])


def _spec(args, *, n, K, G, dgamma, seed=0, snapshot_every=None, keep_snapshots=None, **stops):
    # K, G, dgamma as floats: the key hashes the spec's JSON, where 500 and 500.0 differ, and
    # the figure scripts write them as floats (an int G once keyed a second copy of a run).
    K, G, dgamma = float(K), float(G), float(dgamma)
    spec = dict(n=n, K=K, G=G, dgamma=dgamma, seed=seed, snapshot_every=snapshot_every, **stops)
    solver = SOLVER.get(args.scale)
    if solver is not None:
        spec["solver"] = solver
    return spec


def _run_pickled(args, spec):
    solver = spec.get("solver")
    n, seed, dgamma = spec["n"], spec["seed"], spec["dgamma"]
    stops = _stops(spec)
    cache = args.out / ".cache" / f"run-{_key(spec)}.pkl"
    _drop_cached(args, _key(spec), cache)
    if cache.exists():
        with cache.open("rb") as f:
            res = pickle.load(f)
        res.cached = True
        return res
    lat = jc.TriangularLattice(n, n)
    gamma = jc.random_gamma(seed, lat, dgamma)
    t = time.time()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = jc.simulate(
            lat,
            gamma,
            jc.Params(spec["K"], spec["G"], dgamma),
            snapshot_every=spec["snapshot_every"],
            on_nonconvergence="warn",
            progress=bool(getattr(args, "progress", False)),
            solver=solver or "auto",
            **stops,
        )
    res.wall_s = time.time() - t
    res.n_warnings = sum(1 for x in w if "converge" in str(x.message).lower())
    res.cached = False
    res.spec = spec
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp")
    with tmp.open("wb") as f:
        pickle.dump(res, f)
    tmp.replace(cache)
    return res


# --------------------------------------------------------------------------------------------
# The run-directory store (--store rundir): resumable runs, packed for git
# --------------------------------------------------------------------------------------------

_MODEL_KEYS = ("n", "K", "G", "dgamma", "seed", "snapshot_every", "solver")
CHECKPOINT_EVERY = 50  # events
CHECKPOINT_SECONDS = 300.0
# Tests set this to stop every run-directory run after so many events of the current call, as
# a signal would (the run is checkpointed, packed, and Interrupted is raised).
STOP_AFTER_EVENTS = None
_STOP = {"signal": None}
# Keys of the runs that --no-cache has already recomputed in this process: figures that share a
# run (run_all passes --no-cache to every script) compute it once, as without --no-cache.
_FRESH: set = set()


def _drop_cached(args, key: str, *paths: Path) -> None:
    """With --no-cache, delete the stored run ``paths`` of ``key`` once per process."""
    if not args.no_cache or (str(args.out), key) in _FRESH:
        return
    _FRESH.add((str(args.out), key))
    for path in paths:
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


class Interrupted(RuntimeError):
    """A run-directory run stopped by SIGTERM / SIGINT (or ``STOP_AFTER_EVENTS``) at an event
    boundary; its checkpoint and pack are written, and the next call continues it."""


def script_main(main) -> None:
    """Run a figure script's ``main()`` as a command: a stop by SIGTERM / Ctrl-C (the runs are
    checkpointed and packed) ends it with a one-line message and exit status 130, not a
    traceback."""
    try:
        main()
    except Interrupted as exc:
        print(f"{exc}; run the same command again to continue", file=sys.stderr)
        sys.exit(130)


def _manifest(d: Path) -> dict | None:
    """The run directory's manifest, or None where there is none yet (a half-unpacked or bad
    one raises jaxcrack's RunDirError)."""
    from jaxcrack.rundir import MANIFEST, read_manifest

    return read_manifest(d) if (d / MANIFEST).exists() else None


def _stops(spec) -> dict:
    """The stop and run options of a spec: what is passed on to simulate as keywords."""
    return {k: v for k, v in spec.items() if k not in _MODEL_KEYS}


def _pack_manifest(pack: Path) -> dict | None:
    if not pack.exists():
        return None
    with tarfile.open(pack, "r:xz") as tar:
        return json.load(tar.extractfile("run.json"))


_SNAP_P: dict = {}  # snapshot file -> its p (snapshot files are written once)


def _snapshot_p(f: Path) -> float:
    key = str(f)
    if key not in _SNAP_P:
        with np.load(f) as z:
            _SNAP_P[key] = float(z["p"])
    return _SNAP_P[key]


def pack_run(local: Path, pack: Path, keep_snapshots=None) -> Path:
    """Write the run directory ``local`` as ``pack`` (``.tar.xz``, atomically): run.json,
    gamma.npy, events.csv, the newest checkpoint and the snapshots of the events that
    ``keep_snapshots([(event, p), ...])`` returns."""
    from jaxcrack.checkpoints import list_snapshots

    m = _manifest(local)
    names = ["run.json", "gamma.npy", "events.csv"]
    if m.get("latest_checkpoint"):
        names.append(m["latest_checkpoint"])
    snaps = list_snapshots(local)
    if keep_snapshots is not None and snaps:
        keep = set(keep_snapshots([(k, _snapshot_p(f)) for k, f in snaps]))
        names += [f"snapshots/{f.name}" for k, f in snaps if k in keep]
    pack.parent.mkdir(parents=True, exist_ok=True)
    tmp = pack.with_name(pack.name + ".tmp")
    with tarfile.open(tmp, "w:xz") as tar:
        for name in names:
            info = tar.gettarinfo(local / name, arcname=name)
            info.mtime, info.uid, info.gid, info.uname, info.gname = 0, 0, 0, "", ""
            with (local / name).open("rb") as f:
                tar.addfile(info, f)
    tmp.replace(pack)
    return pack


def restore_run(local: Path, pack: Path) -> bool:
    """Unpack ``pack`` into ``local`` where the pack holds more events than ``local`` (or
    ``local`` holds no run). Returns whether it did."""
    pm = _pack_manifest(pack)
    if pm is None:
        return False
    lm = _manifest(local)
    if lm is not None and int(lm.get("n_events") or 0) >= int(pm.get("n_events") or 0):
        return False
    if local.exists():
        shutil.rmtree(local)
    local.mkdir(parents=True)
    with tarfile.open(pack, "r:xz") as tar:
        try:
            tar.extractall(local, filter="data")
        except TypeError:  # Python < 3.11.4 has no filter; the packs hold plain files only
            tar.extractall(local)
    (local / "checkpoints").mkdir(exist_ok=True)
    (local / "snapshots").mkdir(exist_ok=True)
    return True


class _stop_signals:
    """SIGTERM and SIGINT ask the run to stop at the next event boundary (a second one aborts
    at once); the previous handlers come back on exit. Only in the main thread."""

    def __enter__(self):
        import threading

        self.old = {}
        if threading.current_thread() is not threading.main_thread():
            return self

        def handler(signum, frame):
            if _STOP["signal"] is not None:
                raise KeyboardInterrupt
            _STOP["signal"] = signum
            print(
                f"signal {signum}: stopping at the next event boundary (checkpoint and pack; "
                "again to abort without them)",
                file=sys.stderr,
                flush=True,
            )

        for sig in (signal.SIGTERM, signal.SIGINT):
            self.old[sig] = signal.signal(sig, handler)
        return self

    def __exit__(self, exc_type, exc, tb):
        for sig, h in self.old.items():
            signal.signal(sig, h)
        signum, _STOP["signal"] = _STOP["signal"], None  # it stops this call, not the next one
        if signum is not None and exc_type is None:
            # The run ended in the same step (or every prefetched run finished): the caller
            # still asked to stop, so the scripts after this one must not start.
            raise Interrupted(f"signal {signum}: stopped after the run that was going")
        return False


def _stop_file(out: Path) -> Path:
    """The flag file that asks the worker processes of :func:`_prefetch` to stop."""
    return out / ".runs" / "STOP"


def _run_dir(args, spec, keep_snapshots, load=True):
    from jaxcrack.runloop import Callbacks, simulate_to_dir

    key = _key(spec)
    local = args.out / ".runs" / key
    pack = args.out / "runs" / f"{key}.tar.xz"
    _drop_cached(args, key, local, pack)
    restore_run(local, pack)
    counted = {"events": 0, "snapshots_left_out": 0}
    # Only prefetch workers poll the flag file: a stale one (its process was killed) must not
    # stop the runs of a later call in the main process.
    stop_file = _stop_file(args.out) if getattr(args, "worker", False) else None

    def on_event(ev, runner):
        counted["events"] += 1

    def should_stop():
        limit = STOP_AFTER_EVENTS
        return (
            _STOP["signal"] is not None
            or (limit is not None and counted["events"] >= limit)
            or (stop_file is not None and stop_file.exists())
        )

    def on_message(text):
        if text.startswith("snapshot after event") and "left out" in text:
            # A pack keeps only the snapshots its figure draws: the others are missing on
            # purpose after a restore (counted, reported once).
            counted["snapshots_left_out"] += 1
            return
        print(f"run {key}: {text}", file=sys.stderr, flush=True)

    def on_checkpoint(n, f):
        pack_run(local, pack, keep_snapshots)
        if not args.progress and not getattr(args, "quiet", False):
            on_message(f"checkpoint and pack after {n} events ({time.strftime('%H:%M:%S')})")

    cb = Callbacks(on_event=on_event, on_checkpoint=on_checkpoint, on_message=on_message)
    m = _manifest(local)
    stops_asked = getattr(args, "stops", None)
    moved = _moved_stops(m, stops_asked, key)
    cached = m is not None and m.get("status") == "finished" and not moved
    drawn_unfinished = not cached and getattr(args, "draw_unfinished", False)
    if drawn_unfinished and m is None:
        raise SystemExit(f"--draw-unfinished: run {key} ({spec}) has no stored events yet")
    if drawn_unfinished:
        cached = True  # nothing is computed; the result is the stored state
    if not cached:
        with _stop_signals(), warnings.catch_warnings():
            # Counted in run.json (n_nonconverged), as the pickle store counts the warnings.
            warnings.filterwarnings("ignore", message=".*converge.*")
            if m is not None:
                # An unfinished run first goes on with its own stops (moved ones: below).
                outcome = _resume(local, args, moved, key, should_stop, cb)
                if counted["snapshots_left_out"]:
                    on_message(
                        f"resumed without {counted['snapshots_left_out']} snapshot(s) that "
                        "the pack does not keep"
                    )
            else:
                lat = jc.TriangularLattice(spec["n"], spec["n"])
                stops = _stops(spec)
                solver = spec.get("solver", "auto")
                relax = jc.RelaxOptions(solver).replace(**(getattr(args, "tunables", None) or {}))
                outcome = simulate_to_dir(
                    local,
                    lat,
                    jc.random_gamma(spec["seed"], lat, spec["dgamma"]),
                    jc.Params(spec["K"], spec["G"], spec["dgamma"]),
                    gamma_source={"seed": spec["seed"]},
                    solver=solver,
                    relax_options=relax,
                    snapshot_every=spec["snapshot_every"],
                    on_nonconvergence="warn",
                    checkpoint_every=CHECKPOINT_EVERY,
                    checkpoint_seconds=CHECKPOINT_SECONDS,
                    keep_checkpoints=getattr(args, "keep_checkpoints", None) or 2,
                    should_stop=should_stop,
                    callbacks=cb,
                    **stops,
                )
            if stops_asked and not moved and outcome.status == "finished":
                # A run computed or finished in this call, with the stops it was started with:
                # now the moved ones, by the rule for finished runs.
                moved = _moved_stops(_manifest(local), stops_asked, key)
                if moved:
                    outcome = _resume(local, args, moved, key, should_stop, cb)
        if outcome.status == "interrupted":
            n_ev = outcome.result.n_events
            raise Interrupted(f"run {key} stopped after {n_ev} events; packed into {pack}")
        if outcome.status != "finished":
            raise RuntimeError(f"run {key} ({spec}) failed: {outcome.error}")
    if not load:
        return None
    res = jc.load_run(local)
    if drawn_unfinished:
        args.unfinished[key] = {"events": res.n_events, "stop_reason": res.stop_reason}
    m = _manifest(local)
    res.wall_s = float(m.get("wall_time_s") or 0.0)
    res.n_warnings = int(m.get("n_nonconverged") or 0)
    res.stops_moved = dict(m.get("stops") or {})
    res.cached = cached
    res.spec = spec
    return res


def _moved_stops(manifest, stops, key: str) -> dict:
    """The stop conditions of ``--stop`` (``args.stops``) that a *finished* stored run (its
    ``run.json``; None or an unfinished run give ``{}``: it goes on with its own stops first)
    takes: those that differ from its current ones, and only where the condition that ended it
    is among them (otherwise it stays finished, so a ``--stop`` given to a figure of many runs,
    or to ``run_all.py``, leaves the others as they are). Unchanged values are left out, so the
    same command run again resumes nothing. A ``max_events`` at or below the events run is
    refused here (SystemExit naming the run); a dry fraction or depth already reached is
    refused when the run is reopened (:func:`_resume`)."""
    if not stops or manifest is None or manifest.get("status") != "finished":
        return {}
    from jaxcrack.options import current_options, stop_changes

    now = current_options(manifest)
    moved = {k: v for k, v in stops.items() if now.get(k) != v}
    if manifest.get("stop_reason") not in moved:
        return {}
    try:
        stop_changes(now, moved, int(manifest.get("n_events") or 0))
    except ValueError as exc:
        raise SystemExit(f"--stop: run {key}: {exc}") from None
    return moved


def _resume(local, args, stops, key, should_stop, cb):
    """:func:`jaxcrack.runloop.resume_dir` of a stored run with this call's tunables,
    checkpoints kept and moved ``stops``; a moved stop the run has already met ends the script
    with the library's reason (a run cannot be shortened)."""
    from jaxcrack.runloop import resume_dir

    try:
        return resume_dir(
            local,
            tunables=getattr(args, "tunables", None) or None,
            keep_checkpoints=getattr(args, "keep_checkpoints", None),
            stops=stops or None,
            should_stop=should_stop,
            callbacks=cb,
        )
    except ValueError as exc:
        if not stops:
            raise
        raise SystemExit(f"--stop: run {key}: {exc}") from None


def nonconverged_fraction(res) -> float:
    """Fraction of events whose relaxation (after the flip or in a preceding pressure step)
    did not reach the tolerance."""
    if res.n_events == 0:
        return 0.0
    bad = ~(np.asarray(res.events.converged) & np.asarray(res.events.p_steps_converged))
    return float(np.mean(bad))


def run_summary(res) -> dict:
    obs = res.observables
    last = res.n_events - 1
    out = {
        "n_events": res.n_events,
        "stop_reason": res.stop_reason,
        "p_first": float(res.events.p[0]) if res.n_events else None,
        "p_final": float(res.p),
        "reduced_p_final": (float(res.p) - 1.0) / float(res.params.dgamma),
        "dry_fraction": float(obs.dry_fraction[last]) if res.n_events else 0.0,
        "X_max": float(obs.X_max[last]) if res.n_events else 0.0,
        "X_0": float(obs.X_0[last]) if res.n_events else 0.0,
        "nonconverged_fraction": nonconverged_fraction(res),
        "wall_s": float(getattr(res, "wall_s", 0.0)),
        "cached": bool(getattr(res, "cached", False)),
    }
    if getattr(res, "stops_moved", None):
        out["stops_moved"] = res.stops_moved
    return out


def _prefetch_task(out: str, scale: str, spec: dict, keep_snapshots=None) -> str:
    """One run of :func:`_prefetch`, in a dask worker: ``"finished"`` or ``"interrupted"``."""
    if _stop_file(Path(out)).exists():  # asked to stop before this run started
        return "interrupted"
    args = argparse.Namespace(
        out=Path(out), scale=scale, store="rundir", no_cache=False, progress=False, quiet=True
    )
    args.worker = True
    try:
        _run_dir(args, spec, keep_snapshots, load=False)
    except Interrupted:
        return "interrupted"
    return "finished"


def _ignore_sigint() -> bool:
    """In a worker process: Ctrl-C reaches the whole process group, and the main process
    stops the workers' runs through the flag file instead (at an event boundary)."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread of the worker
        return False
    return True


def _prefetch(args, specs):
    """Bring every unfinished run of ``specs`` (``[(spec, keep_snapshots), ...]``) to its end on
    a LocalCluster of ``args.workers`` single-threaded processes
    (:func:`jaxcrack.sweep.worker_env`). SIGTERM / SIGINT sent to this process stop every
    worker's run at its next event boundary, with a checkpoint and a pack (a flag file that the
    workers poll; runs not started yet do not start), and raise :class:`Interrupted` once they
    all have. A run that fails stops the others the same way, and its error is raised then."""
    import asyncio
    import logging

    from distributed import Client, LocalCluster, wait

    from jaxcrack.sweep import worker_env

    todo, keeps = [], []
    for spec, keep in specs:
        key = _key(spec)
        local, pack = args.out / ".runs" / key, args.out / "runs" / f"{key}.tar.xz"
        _drop_cached(args, key, local, pack)
        restore_run(local, pack)
        m = _manifest(local)
        if (m is None or m.get("status") != "finished") and spec not in todo:
            todo.append(spec)
            keeps.append(keep)
    if not todo:
        return
    stop = _stop_file(args.out)
    stop.parent.mkdir(parents=True, exist_ok=True)
    stop.unlink(missing_ok=True)
    env = worker_env()
    here = str(Path(__file__).resolve().parent)
    # The workers import this module by name (spawned processes also copy sys.path).
    env["PYTHONPATH"] = os.pathsep.join(x for x in (here, os.environ.get("PYTHONPATH")) if x)
    print(f"{len(todo)} run(s) on {min(args.workers, len(todo))} dask worker(s)", flush=True)
    states, errors = [], []
    with _stop_signals():
        cluster = LocalCluster(
            n_workers=min(args.workers, len(todo)),
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
            env=env,
        )
        try:
            with Client(cluster) as client:
                client.run(_ignore_sigint)
                futs = [
                    client.submit(_prefetch_task, str(args.out), args.scale, sp, kp, pure=False)
                    for sp, kp in zip(todo, keeps, strict=True)
                ]
                ticker = None
                if args.progress:
                    from tqdm.auto import tqdm

                    ticker = tqdm(total=len(futs), desc="runs", unit="run", dynamic_ncols=True)
                pending = set(futs)
                while pending:
                    if _STOP["signal"] is not None and not stop.exists():
                        stop.touch()
                    try:
                        done, pending = wait(pending, timeout=2.0, return_when="FIRST_COMPLETED")
                    except (TimeoutError, asyncio.TimeoutError):  # distinct before Python 3.11
                        continue  # nothing finished in 2 s: look at the signals again
                    for f in done:
                        try:
                            states.append(f.result())
                        except Exception as exc:  # the others stop at an event boundary
                            errors.append(exc)
                            stop.touch()
                        if ticker is not None:
                            ticker.update(1)
                if ticker is not None:
                    ticker.close()
        finally:
            cluster.close()
            stop.unlink(missing_ok=True)
    if errors:
        raise RuntimeError(f"{len(errors)} of {len(todo)} prefetched run(s) failed") from errors[0]
    if "interrupted" in states:
        raise Interrupted(
            f"{states.count('interrupted')} of {len(todo)} run(s) stopped; packed into "
            f"{args.out / 'runs'}"
        )


# --------------------------------------------------------------------------------------------
# Physics helpers
# --------------------------------------------------------------------------------------------


def plain_invasion_percolation(lattice, gamma, n_events=None):
    """Conventional invasion percolation without trapping, in NumPy (the reference of the
    G = 0 equivalence of Sec. IV).

    Same rule as the G = 0 check in ``tests/test_invasion.py``: the accessible cells are the wet
    cells sharing an edge with the top surface or with a dry cell; at each step the accessible
    cell with the smallest ``gamma`` dries. Implemented with a heap (ties cannot occur for
    continuous random ``gamma``).

    Returns:
      ``(n_events,)`` int array of cells in drying order (all cells when ``n_events`` is None).
    """
    gamma = np.asarray(gamma, dtype=np.float64)
    nbr = np.asarray(lattice.neighbors)
    M = gamma.size
    n_events = M if n_events is None else min(int(n_events), M)
    queued = np.zeros(M, bool)
    heap = []
    for m in np.flatnonzero(lattice.top_cells):
        heapq.heappush(heap, (gamma[m], int(m)))
        queued[m] = True
    order = []
    while heap and len(order) < n_events:
        _, m = heapq.heappop(heap)
        order.append(m)
        for q in nbr[m]:
            if q >= 0 and not queued[q]:
                queued[q] = True
                heapq.heappush(heap, (gamma[q], int(q)))
    return np.asarray(order, dtype=np.int64)


def fill_ratio(res) -> float:
    """Dry fraction over ``X_max`` at the end of a run: the fraction of the layer above the
    deepest dry cell that is dry. About ``1/Ny`` for one crack a cell wide, O(0.3) for an
    IP cluster."""
    if res.n_events == 0:
        return float("nan")
    xm = float(res.observables.X_max[-1])
    return float(res.observables.dry_fraction[-1]) / xm if xm > 0 else float("nan")


def shear_band_cells(res) -> dict:
    """Wet cells of the final state that have expanded to ``|tr U| < |U_i|/4`` although they do
    not touch a dry cell or the surface: the signature of shear bands ("wet cells in such shear
    bands expand until u_aa ~ 0", Sec. III B). Returns the count and the fraction of wet
    non-interface cells."""
    lat = res.lattice
    phi = np.asarray(res.phi) > 0.5
    from jaxcrack.plot import volumetric_strain_np

    tr = volumetric_strain_np(lat, res.u)
    nbr = np.asarray(lat.neighbors)
    touches_dry = np.array([np.any(phi[q[q >= 0]]) for q in nbr])
    bulk_wet = ~phi & ~touches_dry & ~np.asarray(lat.top_cells)
    Ui = float(jc.analytic.U_i(float(res.p), float(res.params.K)))
    expanded = bulk_wet & (np.abs(tr) < 0.25 * abs(Ui))
    return {
        "count": int(expanded.sum()),
        "fraction_of_bulk_wet": float(expanded.sum() / max(bulk_wet.sum(), 1)),
    }


def first_per_x0_mean(results):
    """``(X0, X1_mean)``: ``X_1`` averaged over runs at equal ``X_0``, each run contributing its
    first event reaching that ``X_0`` (the averaging of :func:`jaxcrack.plot.plot_delta_x`)."""
    from jaxcrack.plot import first_per_x0

    tables = [
        first_per_x0(np.asarray(r.observables.X_0), np.asarray(r.observables.X_1)) for r in results
    ]
    keys = sorted(set().union(*tables))
    X0 = np.array(keys, dtype=np.float64)
    X1 = np.array([np.mean([t[k] for t in tables if k in t]) for k in keys], dtype=np.float64)
    return X0, X1


def alpha_of(results, x0_max=1.0, weighted=True):
    """``alpha'`` of the seed-averaged ``Delta X(X_0)`` (fit on ``X_0 < x0_max``) and the spread
    over seeds: ``(alpha, stderr_of_fit, per_seed_list)``; NaN where a fit has < 2 points.

    ``weighted=False`` uses the moments as printed in the paper, without the cell area
    (``X_k / dV``; then ``X_0 < 1`` means fewer than ``Ny`` dry cells) -- a diagnostic of how
    much ``alpha'`` depends on that convention."""
    X0, X1 = first_per_x0_mean(results)
    if not weighted:
        dV = results[0].lattice.dV
        X0, X1 = X0 / dV, X1 / dV
        return _alpha_unweighted(results, X0, X1, x0_max, dV)
    DX = np.asarray(jc.delta_x(X0, X1))
    try:
        a, err = jc.alpha_prime(X0, DX, x0_max=x0_max)
    except ValueError:
        a, err = float("nan"), float("nan")
    per = []
    for r in results:
        x0, x1 = first_per_x0_mean([r])
        try:
            per.append(jc.alpha_prime(x0, np.asarray(jc.delta_x(x0, x1)), x0_max=x0_max)[0])
        except ValueError:
            per.append(float("nan"))
    return a, err, per


def _alpha_unweighted(results, X0, X1, x0_max, dV):
    def fit(x0, x1):
        try:
            return jc.alpha_prime(x0, np.asarray(jc.delta_x(x0, x1)), x0_max=x0_max)
        except ValueError:
            return float("nan"), float("nan")

    a, err = fit(X0, X1)
    per = []
    for r in results:
        x0, x1 = first_per_x0_mean([r])
        per.append(fit(x0 / dV, x1 / dV)[0])
    return a, err, per


class Timer:
    def __init__(self):
        self.t0 = time.time()

    def __call__(self) -> float:
        return time.time() - self.t0
