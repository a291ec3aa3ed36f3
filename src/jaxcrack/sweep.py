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
    SWEEP_DIR/points/<hash>/seed-<s>/           an ordinary run directory (jaxcrack.rundir)
    SWEEP_DIR/points/<hash>/complete.json       the completion marker
    SWEEP_DIR/summary.csv, SWEEP_DIR/figures/   written by `jaxcrack summarize`

The specification is parsed and hashed in :mod:`jaxcrack.sweep_spec`, the files of a sweep
directory and the markers are :mod:`jaxcrack.sweep_dirs`, ``summarize`` is
:mod:`jaxcrack.sweep_summary`; this module runs the points (in this process or on dask) and
re-exports the public names of the other three.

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
:func:`jaxcrack.runloop.resume_dir` (which rewrites events.csv from the checkpoint, so a retried or
rerun task never appends an event twice), a missing one is started. A marker that does not
verify is never accepted; the point is redone (verified) and the marker rewritten.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
import uuid
from pathlib import Path

from ._checks import setup_process
from .config import model_inputs, sim_options
from .files import RunDirError
from .rundir import MANIFEST, read_manifest
from .runloop import resume_dir, simulate_to_dir
from .sweep_dirs import (
    MARKER,
    POINTS_DIR,
    ensure_point_json,
    expected_settings,
    marker_state,
    point_dir,
    seed_dir_name,
    verify_seed_dir,
    write_listing,
    write_marker,
)
from .sweep_spec import (
    Point,
    SpecError,
    SweepSpec,
    canonical_json,
    load_spec,
    parse_seeds,
    point_hash,
    point_keys,
    spec_from_dict,
)
from .sweep_summary import SUMMARY_COLUMNS, point_row, seed_averaged_delta_x, summarize

__all__ = [
    # sweep_spec
    "SpecError",
    "SweepSpec",
    "Point",
    "load_spec",
    "spec_from_dict",
    "parse_seeds",
    "point_keys",
    "canonical_json",
    "point_hash",
    # sweep_dirs
    "MARKER",
    "POINTS_DIR",
    "point_dir",
    "seed_dir_name",
    "ensure_point_json",
    "marker_state",
    "verify_seed_dir",
    "write_marker",
    "write_listing",
    # this module
    "LOCK_WAIT_S",
    "SweepReport",
    "worker_env",
    "run_seed",
    "prepare",
    "run_point",
    "default_workers",
    "run_sweep",
    # sweep_summary
    "SUMMARY_COLUMNS",
    "seed_averaged_delta_x",
    "point_row",
    "summarize",
]

# Seconds a task waits for a run directory still locked by a dying earlier attempt.
LOCK_WAIT_S = 60.0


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
    unfinished one is continued from its newest valid checkpoint
    (:func:`jaxcrack.runloop.resume_dir` rewrites events.csv from that checkpoint, so a retry
    never appends an event twice), a missing one is started. This is the function dask runs in a
    worker process; it turns on float64 itself. Returns ``{"seed", "status", "n_events",
    "error"}`` with status ``skipped``, ``finished``, ``failed`` or ``interrupted``.
    """
    setup_process()

    run_dir = Path(pdir) / seed_dir_name(seed)
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            if (run_dir / MANIFEST).exists():
                ok, _ = verify_seed_dir(run_dir, params, seed)
                if ok:
                    m = read_manifest(run_dir)
                    return {"seed": seed, "status": "skipped", "n_events": m["n_events"]}
                outcome = resume_dir(
                    run_dir,
                    expect=expected_settings(params),
                    should_stop=should_stop,
                    callbacks=callbacks,
                )
            else:
                opts = {**params, "seed": seed, "gamma_file": None}
                lattice, prm, gamma, source = model_inputs(opts)
                outcome = simulate_to_dir(
                    run_dir,
                    lattice,
                    gamma,
                    prm,
                    gamma_source=source,
                    **sim_options(opts),
                    **cadence,
                    label=label,
                    should_stop=should_stop,
                    callbacks=callbacks,
                )
            break
        except RunDirError as exc:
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
    :func:`jaxcrack.runloop.simulate_to_dir`). Returns ``"skipped"`` (already complete),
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
