"""Running into a run directory, and resuming one: :func:`simulate_to_dir`, :func:`resume_dir`.

The run loop drives a :class:`jaxcrack.invasion.Runner` event by event and writes the files of
a run directory (:mod:`jaxcrack.rundir`) as it goes: one ``events.csv`` line per flip, the
snapshots, and a checkpoint after the initial relaxation, every ``checkpoint_every`` events or
``checkpoint_seconds`` seconds, when asked to stop, on a failure and at the end.

**Resume.** :func:`resume_dir` picks the newest checkpoint that verifies, removes what was
written after it (snapshots, log lines, temporary files), and continues with
:class:`jaxcrack.invasion.Runner`. On one machine and backend the continued run is bitwise the
uninterrupted one: the state is saved exactly (float64 arrays) and the same compiled step runs
on it.

The crash-test hook of the checkpoint writes is described in :mod:`jaxcrack.files`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .checkpoints import (
    CKPT_DIR,
    SNAP_DIR,
    EventLog,
    checkpoint_arrays,
    checkpoint_file,
    events_csv_bytes,
    list_checkpoints,
    list_snapshots,
    load_snapshots,
    read_checkpoint,
    reopened,
    resume_point_from,
    write_snapshot,
)
from .files import (
    CheckpointError,
    DirLock,
    RunDirError,
    atomic_write,
    crash_test,
    npz_bytes,
    remove_temp_files,
    slow_start_test,
    utc_now,
)
from .options import (
    DEFAULT_GTOL,
    DEFAULT_SOLVER,
    RelaxOptions,
    RunOptions,
    current_options,
    relax_options_of,
    stop_changes,
    tunables_of,
    with_tunables,
)
from .rundir import (
    EVENTS_CSV,
    GAMMA_FILE,
    MANIFEST,
    check_expected,
    check_major_version,
    fingerprint,
    lattice_from,
    new_manifest,
    params_from,
    prepare_dir,
    read_gamma,
    read_manifest,
    remove_run_files,
    write_manifest,
)

__all__ = [
    "RunFailed",
    "RunOutcome",
    "Callbacks",
    "check_cadence",
    "simulate_to_dir",
    "resume_dir",
    "session_entry",
    "recorded_tunables",
]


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


def check_cadence(checkpoint_every, checkpoint_seconds, keep_checkpoints) -> None:
    """``ValueError`` naming the setting unless ``checkpoint_every`` is ``None`` or an integer
    >= 1, ``checkpoint_seconds`` ``None`` or a finite number > 0, ``keep_checkpoints`` an
    integer >= 2."""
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


def simulate_to_dir(
    path,
    lattice,
    gamma,
    params,
    *,
    options: RunOptions | None = None,
    gamma_source=None,
    stop_depth=None,
    stop_dry_fraction=None,
    max_events=None,
    p_max=None,
    solver=DEFAULT_SOLVER,
    gtol=DEFAULT_GTOL,
    maxiter=None,
    snapshot_every=None,
    on_nonconvergence="warn",
    start="onset",
    p_search="step",
    checkpoint_every=50,
    checkpoint_seconds=60.0,
    keep_checkpoints=2,
    relax_options: RelaxOptions | None = None,
    overwrite=False,
    label: str | None = None,
    should_stop: Callable[[], bool] | None = None,
    callbacks: Callbacks | None = None,
) -> RunOutcome:
    """Run :func:`jaxcrack.simulate` with its results and checkpoints in the directory ``path``.

    The run options are those of :func:`jaxcrack.simulate`, as keywords or as one
    :class:`~jaxcrack.options.RunOptions` (``options=``, then the keywords keep their defaults;
    ``gtol=None`` means the default too). A checkpoint is written after the initial relaxation,
    every ``checkpoint_every`` events or ``checkpoint_seconds`` seconds (whichever comes first),
    when ``should_stop()`` turns true (checked at every event boundary; the run then ends as
    ``"interrupted"``), on a failure (the last good state) and at the end. The newest
    ``keep_checkpoints`` (>= 2) checkpoints are kept. ``relax_options`` sets the relaxation's
    tunables (:class:`~jaxcrack.options.RelaxOptions` with the run's solver, gtol and maxiter;
    default: the run's own); they are recorded per session in the manifest, not in the
    fingerprint, and :func:`resume_dir` carries them on. ``label`` is stored in the manifest
    (``jaxcrack demo`` marks its own directories with it). ``gamma_source`` (JSON) records where
    gamma came from, e.g. ``{"seed": 0}``.

    The directory lock (:class:`~jaxcrack.files.DirLock`) is taken first and held to the end,
    so a second process on ``path`` is refused ("in use by another jaxcrack process") whatever
    moment it starts. Invalid input raises ``ValueError`` (a
    :class:`~jaxcrack.rundir.RunDirError` for the directory) before any run file is written; a
    directory this call created is then removed again. Returns a :class:`RunOutcome`.
    """
    from .disorder import check_gamma, warn_gamma_range
    from .invasion import Runner
    from .lattice import TriangularLattice
    from .results import versions as run_versions

    path = Path(path)
    check_cadence(checkpoint_every, checkpoint_seconds, keep_checkpoints)
    kw = dict(
        stop_depth=stop_depth,
        stop_dry_fraction=stop_dry_fraction,
        max_events=max_events,
        p_max=p_max,
        solver=solver,
        gtol=DEFAULT_GTOL if gtol is None else gtol,
        maxiter=maxiter,
        snapshot_every=snapshot_every,
        on_nonconvergence=on_nonconvergence,
        start=start,
        p_search=p_search,
    )
    if options is None:
        options = RunOptions(**kw)
    elif not isinstance(options, RunOptions):
        raise ValueError(f"options must be a RunOptions, got {type(options).__name__}")
    elif RunOptions(**kw) != RunOptions():
        raise ValueError("pass either options or the run keywords, not both")
    ropts = relax_options_of(options, relax_options)
    opts_d = options.to_dict()
    versions = run_versions()
    cadence = {
        "every_events": checkpoint_every,
        "every_seconds": checkpoint_seconds,
        "keep": keep_checkpoints,
    }
    if path.exists() and not path.is_dir():
        raise RunDirError(f"output path {path} exists and is not a directory")
    created = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunDirError(f"cannot create the output directory {path}: {exc}") from None
    # The lock comes first and is held to the end: every check of the directory below and the
    # files written after the start relaxation belong to this process alone.
    try:
        lock = DirLock(path)
    except RunDirError:
        if created:
            _remove_empty_dir(path)
        raise
    with lock:
        try:
            if isinstance(lattice, TriangularLattice):
                gamma = check_gamma(gamma, lattice)
                warn_gamma_range(gamma, params.dgamma)
                manifest, gamma_bytes = new_manifest(
                    lattice, params, gamma, gamma_source, opts_d, cadence, versions
                )
                # Refuse an occupied directory before the (slow) start relaxation.
                prepare_dir(
                    path,
                    (manifest["lattice"], manifest["params"], manifest["gamma"]["sha256"], opts_d),
                    overwrite,
                )
            slow_start_test()
            # Validates every input (ValueError) and relaxes the start state.
            runner = Runner(lattice, gamma, params, options=options, relax_options=ropts)
        except BaseException:
            if created:
                _remove_empty_dir(path)
            raise
        if overwrite:
            remove_run_files(path)
        (path / CKPT_DIR).mkdir(exist_ok=True)
        (path / SNAP_DIR).mkdir(exist_ok=True)
        # Temporary files of a process killed before its run.json existed.
        remove_temp_files(path, path / CKPT_DIR, path / SNAP_DIR)
        manifest["label"] = label
        manifest["onset_index"] = runner.onset_index
        manifest["p_max_index"] = runner.p_max_index
        atomic_write(path / GAMMA_FILE, gamma_bytes)
        empty = runner.resume_point().columns
        atomic_write(path / EVENTS_CSV, events_csv_bytes(empty, runner.dp, float(params.dgamma)))
        manifest["sessions"].append(session_entry(0, versions, ropts))
        write_manifest(path, manifest)
        return _drive(
            path, manifest, runner, should_stop, callbacks or Callbacks(), resumed_from=None
        )


def session_entry(from_event: int, versions: dict, ropts: RelaxOptions) -> dict:
    """The manifest's record of one session of a run: when it started, from which event, the
    versions, every field of its :class:`~jaxcrack.options.RelaxOptions` (``relax_options``,
    so a later change of a package default stays visible) and those of its tunables that
    differ from the defaults (``tunables``, which :func:`resume_dir` carries on)."""
    return {
        "started": utc_now(),
        "from_event": from_event,
        "versions": versions,
        "relax_options": dataclasses.asdict(ropts),
        "tunables": tunables_of(ropts),
    }


def recorded_tunables(manifest: dict) -> dict:
    """The ``tunables`` of the newest session that recorded them (``{}`` for runs made before
    sessions recorded them: those ran at the package defaults of their day)."""
    for sess in reversed(manifest.get("sessions") or []):
        if isinstance(sess, dict) and isinstance(sess.get("tunables"), dict):
            return dict(sess["tunables"])
    return {}


def _remove_empty_dir(path: Path) -> None:
    """Remove ``path`` (created by this run, refused before anything was written) and its lock
    file; leave it where anything else is in it."""
    try:
        (path / ".lock").unlink()
        path.rmdir()
    except OSError:
        pass


def resume_dir(
    path,
    *,
    expect: dict | None = None,
    checkpoint_every=None,
    checkpoint_seconds=None,
    keep_checkpoints=None,
    tunables: dict | None = None,
    stops: dict | None = None,
    should_stop: Callable[[], bool] | None = None,
    callbacks: Callbacks | None = None,
) -> RunOutcome:
    """Continue the run in ``path`` from its newest valid checkpoint.

    ``expect`` may hold lattice sizes (``nx``, ``ny``), parameters (``K``, ``G``, ...) and run
    options (see :data:`~jaxcrack.options.RUN_OPTION_NAMES`) that the caller means to resume
    with; any that differ from the run directory's make this raise
    :class:`~jaxcrack.rundir.RunDirError`, as do a different major version of jaxcrack, a
    manifest or gamma file that does not match its checksums, and checkpoints written with other
    parameters. ``checkpoint_every`` / ``checkpoint_seconds`` / ``keep_checkpoints`` change the
    cadence from now on. The relaxation keeps the tunables of the run's last session
    (:func:`recorded_tunables`); ``tunables`` (``{name: value}``, names from
    :data:`~jaxcrack.options.RELAX_TUNABLES`) changes some of them from now on, and the new
    session records them. They change how fast each relaxation converges, not gtol, so a run
    continued with other tunables is the same run to within the margin analysis of
    docs/convergence.md (a near-tie may still part). ``stops`` (``{name: value}``, names from
    :data:`~jaxcrack.options.STOP_OPTION_NAMES`; ``None`` drops a condition) moves where the run
    stops, also for a finished run, which then goes on from its last event: the events before
    the old stop are those of a run started with the new one, so the fingerprint (of the run as
    it was started) is kept and ``run.json`` records them as ``stops`` and in the session
    (after a ``p_max`` stop, the next event's ``p_steps`` counts only the pressure steps of the
    new session). A moved condition that the run already meets (a ``max_events`` at or below
    the events run, a dry fraction or depth already reached) is refused, and a run stays
    finished while any condition is met at its last state (:func:`~jaxcrack.checkpoints.reopened`).
    Returns a :class:`RunOutcome`.
    """

    path = Path(path)
    cb = callbacks or Callbacks()
    manifest = read_manifest(path)
    check_major_version(path, manifest, "resume")
    if manifest.get("resumable") is False:
        raise RunDirError(f"{path} was written by save_run and holds no run options to resume")
    lattice_d, params_d = manifest["lattice"], manifest["params"]
    options = manifest["options"]
    check_expected(path, manifest, expect)
    gamma = read_gamma(path, manifest)
    fp = fingerprint(lattice_d, params_d, manifest["gamma"]["sha256"], options)
    if fp != manifest["fingerprint"]:
        raise RunDirError(
            f"refusing to resume {path}: the parameters in {MANIFEST} do not match the "
            "fingerprint the run was started with (the manifest was edited?)"
        )
    lattice = lattice_from(manifest)
    params = params_from(manifest)
    if gamma.shape != (lattice.num_cells,):
        raise RunDirError(
            f"refusing to resume {path}: gamma has shape {gamma.shape}, the lattice "
            f"{lattice.nx}x{lattice.ny} needs ({lattice.num_cells},)"
        )
    cad = dict(manifest.get("checkpointing", {}))
    changes = {
        "every_events": checkpoint_every,
        "every_seconds": checkpoint_seconds,
        "keep": keep_checkpoints,
    }
    changes = {k: v for k, v in changes.items() if v is not None}
    if changes:
        # The same validation as a new run's (0 is refused, not taken as "unchanged").
        new = {"every_events": None, "every_seconds": None, "keep": 2, **cad, **changes}
        check_cadence(new["every_events"], new["every_seconds"], new["keep"])
        cad.update(changes)
        manifest["checkpointing"] = cad
    changed = stop_changes(current_options(manifest), stops, int(manifest.get("n_events") or 0))
    if changed:
        manifest["stops"] = {**manifest.get("stops", {}), **changed}
    run_opts = RunOptions.from_dict(current_options(manifest))
    if tunables is not None and not isinstance(tunables, dict):
        raise ValueError(f"tunables must be a dict {{name: value}}, got {type(tunables).__name__}")
    ropts = with_tunables(run_opts, {**recorded_tunables(manifest), **(tunables or {})})

    lock = DirLock(path)
    with lock:
        return _resume_locked(
            path, manifest, lattice, params, gamma, run_opts, ropts, should_stop, cb, changed
        )


def _resume_locked(
    path, manifest, lattice, params, gamma, options, ropts, should_stop, cb, stops_changed=None
):
    from .invasion import Runner
    from .results import versions as run_versions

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
    remove_temp_files(path, path / CKPT_DIR, path / SNAP_DIR)
    if found is None:
        cb.call("on_message", "no valid checkpoint: starting the run again from the beginning")
        n0 = 0
        runner = Runner(lattice, gamma, params, options=options, relax_options=ropts)
        snaps_keep = []
    else:
        n0, f, arrays = found
        snaps_keep = [int(k) for k in arrays["snapshot_events"]]
        snapshots = load_snapshots(path, manifest, snaps_keep, cb.on_message)
        point = resume_point_from(arrays, snapshots)
        runner = Runner(lattice, gamma, params, options=options, relax_options=ropts, resume=point)
        if stops_changed:
            again = reopened(point, options, runner.p_max_index, stops_changed)
            if again is not point:
                runner = Runner(lattice, gamma, params, options=options, relax_options=ropts,
                                resume=again)  # fmt: skip
        cb.call("on_message", f"resuming from {CKPT_DIR}/{f.name} (after event {n0})")
        if runner.onset_index != manifest.get("onset_index", runner.onset_index):
            raise RunDirError(f"refusing to resume {path}: onset index differs from the manifest")
    # Truncate whatever was written after the checkpoint.
    dropped = [f for k, f in list_snapshots(path) if k not in snaps_keep]
    for f in dropped:
        f.unlink()
    cols = runner.resume_point().columns
    atomic_write(path / EVENTS_CSV, events_csv_bytes(cols, runner.dp, float(params.dgamma)))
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
    versions = run_versions()
    manifest["sessions"].append(session_entry(n0, versions, ropts))
    if stops_changed:
        manifest["sessions"][-1]["stops"] = dict(stops_changed)
        cb.call(
            "on_message",
            "stop conditions changed: "
            + ", ".join(f"{k} = {v!r}" for k, v in stops_changed.items()),
        )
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
    write_manifest(path, manifest)
    return _drive(path, manifest, runner, should_stop, cb, resumed_from=n0)


def _write_checkpoint(path, manifest, runner, wall_time_s, cb) -> Path:
    crash_test.next_checkpoint()
    n = runner.n_events(0)
    f = checkpoint_file(path, n)
    atomic_write(f, npz_bytes(checkpoint_arrays(runner, manifest, wall_time_s)), crash=True)
    crash_test.maybe("after")
    keep = int(manifest.get("checkpointing", {}).get("keep", 2))
    ckpts = list_checkpoints(path)
    for _, old in ckpts[: max(0, len(ckpts) - keep)]:
        if old != f:
            old.unlink()
    manifest["n_events"] = n
    manifest["latest_checkpoint"] = f"{CKPT_DIR}/{f.name}"
    manifest["wall_time_s"] = float(wall_time_s)
    write_manifest(path, manifest)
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
    log = EventLog(path / EVENTS_CSV, runner.dp, float(runner.params.dgamma))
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
                    sf = write_snapshot(path, manifest, ev.snapshot)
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
                sf = write_snapshot(path, manifest, final)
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
    except OSError as exc:  # a full disk, a folder made read-only: keep what was checkpointed
        _mark_write_failed(path, manifest, runner, exc)
        raise RunFailed(
            f"cannot write the run directory: {exc}. The run is marked failed at event "
            f"{runner.n_events(0)}; free space (or make {path} writable) and continue it with "
            f"`jaxcrack resume {path}`",
            runner.n_events(0),
            exc,
        ) from exc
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


def _mark_write_failed(path, manifest, runner, exc) -> None:
    """Best effort: status ``failed`` in run.json (it may not fit on a full disk either; the
    checkpoints written so far are what resume uses in any case)."""
    remove_temp_files(path, path / CKPT_DIR, path / SNAP_DIR)
    # Snapshots after the newest checkpoint: resume removes them anyway; free their space
    # for run.json.
    for k, f in list_snapshots(path):
        if k > int(manifest.get("n_events") or 0):
            try:
                f.unlink()
            except OSError:
                pass
    manifest["status"] = "failed"
    manifest["stop_reason"] = "failed"
    manifest["failed_event"] = runner.n_events(0)
    manifest["error"] = f"cannot write the run directory: {exc}"
    try:
        write_manifest(path, manifest)
    except OSError:
        pass


def _converged_rec(r) -> bool:
    return bool(r.converged and r.p_steps_converged)
