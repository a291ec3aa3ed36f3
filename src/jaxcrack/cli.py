"""The ``jaxcrack`` command line: ``run``, ``resume``, ``plot``, ``info``, ``demo``, ``sweep``,
``summarize`` and ``calibrate``.

Exit codes: 0 success; 2 invalid input (the message names the parameter), including a run
directory that cannot be used as asked; 1 a failed run (the message names the event and the
reason; the last good state is checkpointed); 130 / 143 a run stopped by SIGINT / SIGTERM at an
event boundary (checkpoint written; continue it with ``jaxcrack resume DIR``).

JAX is imported only by the commands that need it, so ``--help`` and option errors are fast.
The parser is :mod:`jaxcrack.cli_parser`, the settings and their defaults
:mod:`jaxcrack.config`, the terminal output :mod:`jaxcrack.cli_output`.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import re
import signal
import sys
import time
import warnings
from pathlib import Path

from ._checks import setup_process
from .cli_output import Reporter, StopFlag, info_lines, run_callbacks, warning_printer
from .cli_parser import PROG, build_parser
from .config import (
    CADENCE_KEYS,
    DEFAULTS,
    NONE,
    RUN_KEYS,
    UsageError,
    default_snapshot_every,
    load_config,
    model_inputs,
    sim_options,
)
from .options import RunOptions, current_options, parse_stop, parse_tunables, with_tunables

__all__ = ["main", "build_parser"]

# --------------------------------------------------------------------------------------------
# Options: defaults < config file < command line
# --------------------------------------------------------------------------------------------


def _merged(args, keys) -> tuple[dict, set]:
    """``(options, explicitly given keys)`` from defaults, --config and the command line."""
    conf = load_config(args.config) if getattr(args, "config", None) else {}
    given = set()
    opts = {}
    for key in keys:
        cli = getattr(args, key, None)
        if cli is not None:
            v, src = cli, "cli"
        elif key in conf:
            v, src = conf[key], "config"
        else:
            v, src = DEFAULTS[key], None
        if src:
            given.add(key)
        opts[key] = None if v is NONE else v
    return opts, given


# --------------------------------------------------------------------------------------------
# Terminal output
# --------------------------------------------------------------------------------------------


def _finish(outcome, rep, cmd, sigflag) -> int:
    res = outcome.result
    dg = float(res.params.dgamma)
    last = (lambda a: float(a[-1])) if res.n_events else (lambda a: 0.0)
    summary = (
        f"{res.n_events} events, (p-1)/dgamma = {(res.p - 1) / dg:.4f}, dry fraction "
        f"{last(res.observables.dry_fraction):.4f}, X_max {last(res.observables.X_max):.3f}"
    )
    if outcome.status == "finished":
        rep.log(f"finished: {summary}, stop reason {res.stop_reason}; results in {outcome.path}")
        return 0
    if outcome.status == "interrupted":
        name = signal.Signals(sigflag.signum).name if sigflag.signum else "request"
        print(
            f"{cmd}: interrupted by {name} after {summary}; checkpoint written. Continue with "
            f"`jaxcrack resume {outcome.path}`",
            file=sys.stderr,
        )
        return 128 + (sigflag.signum or signal.SIGINT)
    print(
        f"{cmd}: error: run failed at event {outcome.failed_event}: {outcome.error}. The state "
        f"before that event is checkpointed in {outcome.path} (status 'failed'; see "
        f"`jaxcrack info {outcome.path}`)",
        file=sys.stderr,
    )
    return 1


def _default_out(nx, ny) -> str:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return str(Path("runs") / f"{stamp}-{nx}x{ny}")


def cmd_run(args, *, label=None, cmd="jaxcrack run") -> int:
    if getattr(args, "seeds", None) is not None:
        return cmd_run_seeds(args)
    opts, given = _merged(args, list(RUN_KEYS))
    if "seed" in given and opts.get("gamma_file"):
        raise UsageError("give either seed or gamma_file, not both")
    if opts["snapshot_every"] is None:
        opts["snapshot_every"] = default_snapshot_every(
            opts["nx"], opts["stop_depth"], opts["max_events"]
        )
    out = Path(opts["out"] or _default_out(opts["nx"], opts["ny"]))
    relax = with_tunables(RunOptions(**sim_options(opts)), _tunables(args))
    setup_process()
    from . import analytic
    from .runloop import simulate_to_dir

    lattice, params, gamma, source = model_inputs(opts)
    rep = Reporter(
        quiet=args.quiet, progress=args.progress, total=opts["max_events"], dgamma=opts["dgamma"]
    )
    try:
        gmin = analytic.surface_gamma_min(lattice, gamma)
        if analytic.air_invades(float(params.K), float(params.G), gmin, params.nu):
            pc = analytic.surface_onset_pressure(lattice, gamma, params.K, params.G, params.nu)
            onset = (
                f"analytic onset p_c = {pc:.9g} ((p_c-1)/dgamma = {(pc - 1) / opts['dgamma']:.4f})"
            )
        else:
            onset = "K + G below the hardness condition"
        rep.log(
            f"{cmd}: {lattice.nx} x {lattice.ny} lattice ({lattice.num_cells} cells), "
            f"K = {opts['K']:g}, G = {opts['G']:g}, dgamma = {opts['dgamma']:g}, "
            f"nu = {opts['nu']:g}, gamma {json.dumps(source)}; {onset}; -> {out}"
        )
        with StopFlag(rep) as flag, warnings.catch_warnings():
            warnings.simplefilter("always", RuntimeWarning)
            warnings.showwarning = warning_printer(rep)
            outcome = simulate_to_dir(
                out,
                lattice,
                gamma,
                params,
                gamma_source=source,
                **sim_options(opts),
                checkpoint_every=opts["checkpoint_every"],
                checkpoint_seconds=opts["checkpoint_seconds"],
                keep_checkpoints=opts["keep_checkpoints"],
                relax_options=relax,
                overwrite=getattr(args, "overwrite", False),
                label=label,
                should_stop=flag,
                callbacks=run_callbacks(rep),
            )
    finally:
        rep.close()
    args._outcome = outcome
    return _finish(outcome, rep, cmd, flag)


def _tunables(args) -> dict:
    """``--tunable NAME=VALUE`` options as ``{name: value}`` (``UsageError`` on a bad one)."""
    try:
        return parse_tunables(getattr(args, "tunable", None))
    except ValueError as exc:
        raise UsageError(f"--tunable: {exc}") from None


def _stops(args) -> dict:
    """``--stop NAME=VALUE`` options as ``{name: value}`` (``UsageError`` on a bad one; the
    values' ranges are checked by :func:`jaxcrack.runloop.resume_dir`)."""
    try:
        return dict(parse_stop(t) for t in getattr(args, "stop", None) or [])
    except ValueError as exc:
        raise UsageError(f"--stop: {exc}") from None


def cmd_resume(args) -> int:
    keys = [k for k in RUN_KEYS if k not in CADENCE_KEYS and k != "out"]
    conf = load_config(args.config) if args.config else {}
    expect = {}
    for key in keys:
        v = getattr(args, key, None)
        if v is None:
            v = conf.get(key)
        if v is not None and key not in ("seed", "gamma_file"):
            expect[key] = None if v is NONE else v
    setup_process()
    from .rundir import check_expected, read_manifest
    from .runloop import check_cadence, resume_dir

    # The cadence is validated as `run` validates it, before anything else (0 is refused).
    keep = getattr(args, "keep_checkpoints", None)
    check_cadence(args.checkpoint_every, args.checkpoint_seconds, 2 if keep is None else keep)
    tunables = _tunables(args)
    stops = _stops(args)

    path = Path(args.dir)
    m = read_manifest(path)
    src = m.get("gamma", {}).get("source") or {}
    for key in ("seed", "gamma_file"):
        v = getattr(args, key, None)
        if v is None:
            v = conf.get(key)
        have = src.get("seed") if key == "seed" else src.get("file")
        if v is not None and v is not NONE:
            want = str(Path(v).resolve()) if key == "gamma_file" else v
            if want != have:
                raise UsageError(
                    f"refusing to resume {path} with different settings ({key}: {have!r} in the "
                    f"run directory, {v!r} given)"
                )
    check_expected(path, m, expect)
    with_tunables(RunOptions.from_dict(m["options"]), tunables)  # a bad value: exit 2 now
    if m.get("status") == "finished" and not stops:
        print(f"jaxcrack resume: {path} is already finished ({m.get('n_events')} events)")
        return 0
    rep = Reporter(
        quiet=args.quiet,
        progress=args.progress,
        total={**current_options(m), **stops}.get("max_events"),
        initial=int(m.get("n_events") or 0),
        dgamma=float(m["params"]["dgamma"]),
    )
    try:
        rep.log(f"jaxcrack resume: {path} (status {m.get('status')}, {m.get('n_events')} events)")
        with StopFlag(rep) as flag, warnings.catch_warnings():
            warnings.simplefilter("always", RuntimeWarning)
            warnings.showwarning = warning_printer(rep)
            outcome = resume_dir(
                path,
                expect=expect,
                checkpoint_every=args.checkpoint_every,
                checkpoint_seconds=args.checkpoint_seconds,
                keep_checkpoints=keep,
                tunables=tunables,
                stops=stops or None,
                should_stop=flag,
                callbacks=run_callbacks(rep),
            )
        if rep.bar is not None and outcome.resumed_from is not None:
            rep.bar.n = outcome.result.n_events
    finally:
        rep.close()
    return _finish(outcome, rep, "jaxcrack resume", flag)


def _formats(text):
    fmts = tuple(f.strip().lstrip(".").lower() for f in text.split(",") if f.strip())
    bad = [f for f in fmts if f not in ("png", "pdf", "svg", "jpg", "jpeg", "eps", "ps")]
    if bad or not fmts:
        raise UsageError(
            f"formats must be a comma-separated list of png, pdf, svg, ...; got {text!r}"
        )
    return fmts


def _plot_dir(path, folder, formats, scale, frames, movie, rep):
    from .plot import save_run_figures
    from .rundir import load_run

    res = load_run(path, on_message=rep.warn)
    paths = save_run_figures(res, folder, formats=formats, scale=scale, frames=frames, movie=movie)
    rep.log(f"wrote {len(paths)} figure files to {folder}")
    return res, paths


def cmd_plot(args) -> int:
    formats = _formats(args.formats)
    if not (args.scale > 0 and math.isfinite(args.scale)):
        raise UsageError(f"scale must be > 0, got {args.scale}")
    setup_process()
    path = Path(args.dir)
    folder = Path(args.out) if args.out else path / "figures"
    rep = Reporter(quiet=args.quiet, progress=False)
    from .rundir import read_manifest

    read_manifest(path)
    _plot_dir(path, folder, formats, args.scale, args.frames, args.movie, rep)
    return 0


def cmd_info(args) -> int:
    from .rundir import run_summary
    from .runloop import recorded_tunables

    s = run_summary(args.dir)
    if args.json:
        print(json.dumps(s, indent=2))
        return 2 if s["problems"] else 0
    lines = info_lines(s, recorded_tunables(s["manifest"]))
    print("\n".join(lines))
    for p in s["problems"]:
        print(f"jaxcrack info: warning: {p}", file=sys.stderr)
    return 2 if s["problems"] else 0


def cmd_demo(args) -> int:
    from .rundir import MANIFEST, read_manifest

    formats = _formats(args.formats)
    out = Path(args.out)
    overwrite = False
    if (out / MANIFEST).exists():
        try:
            overwrite = read_manifest(out).get("label") == "demo"
        except ValueError:
            overwrite = False
        if not overwrite:
            raise UsageError(
                f"{out} holds a run that jaxcrack demo did not write; choose another --out"
            )
    ns = argparse.Namespace(
        config=None,
        out=str(out),
        overwrite=overwrite,
        nx=args.nx,
        ny=args.ny,
        seed=args.seed,
        max_events=args.max_events,
        solver=args.solver,
        stop_depth=0.5,
        K=1e4,
        G=1e3,
        dgamma=1e-3,
        quiet=args.quiet,
        progress=args.progress,
    )
    t0 = time.perf_counter()
    code = cmd_run(ns, label="demo", cmd="jaxcrack demo")
    if code != 0:
        return code
    rep = Reporter(quiet=args.quiet, progress=False)
    res, paths = _plot_dir(out, out / "figures", formats, 5.0, False, args.movie, rep)
    from .plot import onset_reduced_pressure

    if res.n_events:
        x_first = (float(res.events.p[0]) - 1) / float(res.params.dgamma)
        rep.log(
            f"first flip at (p-1)/dgamma = {x_first:.4f}; analytic onset "
            f"{onset_reduced_pressure(res):.4f} (one pressure step = 1/500)"
        )
    rep.log(f"demo done in {time.perf_counter() - t0:.1f} s: figures in {out / 'figures'}")
    for q in paths:
        if q.suffix in (".png", ".gif"):
            rep.log(f"  {q}")
    return 0


def cmd_run_seeds(args) -> int:
    """``jaxcrack run --seeds START:STOP``: one run directory ``OUT/seed-<s>`` per seed, run one
    after another with everything a single run does (checkpoints, SIGINT/SIGTERM). A seed
    directory that already holds this run is continued (finished: skipped, unfinished:
    resumed; its settings are checked), so rerunning the command completes an interrupted
    ensemble; ``--overwrite`` starts every seed again."""
    from .rundir import MANIFEST
    from .sweep import parse_seeds, seed_dir_name

    if args.seed is not None:
        raise UsageError("give --seed or --seeds, not both")
    seeds = parse_seeds(args.seeds, "--seeds")
    opts, _ = _merged(args, list(RUN_KEYS))
    if opts.get("gamma_file"):
        raise UsageError("--seeds draws gamma from each seed; it cannot be used with gamma_file")
    if opts["snapshot_every"] is None:
        opts["snapshot_every"] = default_snapshot_every(
            opts["nx"], opts["stop_depth"], opts["max_events"]
        )
    base = Path(opts["out"] or _default_out(opts["nx"], opts["ny"]))
    if (base / MANIFEST).exists() or (base / ".lock").exists():
        raise UsageError(
            f"{base} is a run directory; --seeds writes one run directory per seed into "
            f"{base}/seed-<s>/ and needs an --out that is not itself a run directory"
        )
    rep = Reporter(quiet=args.quiet, progress=False)
    rep.log(f"jaxcrack run: {len(seeds)} seeds ({args.seeds}) -> {base}/seed-<s>")
    codes = {}
    for s in seeds:
        out = base / seed_dir_name(s)
        if (out / MANIFEST).exists() and not args.overwrite:
            keys = [k for k in RUN_KEYS if k not in CADENCE_KEYS and k not in ("out", "gamma_file")]
            ns = argparse.Namespace(
                dir=str(out),
                config=None,
                quiet=args.quiet,
                progress=args.progress,
                checkpoint_every=None,
                checkpoint_seconds=None,
                keep_checkpoints=None,
                tunable=args.tunable,
                gamma_file=None,
                **{k: opts[k] for k in keys if k != "seed"},
                seed=s,
            )
            code = cmd_resume(ns)
        else:
            ns = argparse.Namespace(**vars(args))
            ns.seeds, ns.seed, ns.out = None, s, str(out)
            ns.snapshot_every = opts["snapshot_every"]
            code = cmd_run(ns, cmd=f"jaxcrack run (seed {s})")
        if code in (130, 143):  # interrupted: stop the ensemble, the checkpoint is written
            return code
        codes[s] = code
    failed = [s for s, c in codes.items() if c != 0]
    rep.log(
        f"jaxcrack run: {len(seeds) - len(failed)} of {len(seeds)} seeds finished in {base}"
        + (f"; failed: {failed}" if failed else "")
    )
    return max(codes.values()) if failed else 0


def _sweep_dir(args, spec) -> Path:
    if args.out:
        return Path(args.out)
    if spec.out:
        return Path(spec.out)
    return Path(args.spec).with_suffix("")


def cmd_sweep(args) -> int:
    from . import sweep as sw

    spec = sw.load_spec(args.spec)  # validates every point before anything starts
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"workers must be an integer >= 1, got {args.workers}")
    if args.retries < 0:
        raise UsageError(f"retries must be an integer >= 0, got {args.retries}")
    n = len(spec.points)
    if args.point_index is not None and not 0 <= args.point_index < n:
        raise UsageError(
            f"point-index {args.point_index} is out of range: {args.spec} has {n} points "
            f"(0 .. {n - 1})"
        )
    out = _sweep_dir(args, spec)
    if out.exists() and not out.is_dir():
        raise UsageError(f"sweep directory {out} exists and is not a directory")
    rep = Reporter(quiet=args.quiet, progress=False)
    if args.dry_run:
        print(f"{n} points -> {out}")
        for p in spec.points:
            state = sw.marker_state(sw.point_dir(out, p), p)[0]
            state = {"absent": "pending", "invalid": "invalid marker"}.get(state, state)
            print(f"{p.index:4d}  {p.hash}  {state:8s}  {p.describe()}")
        return 0
    t0 = time.perf_counter()
    if args.point_index is not None or args.serial:
        setup_process()
        sw.write_listing(out, spec)
        idx = [args.point_index] if args.point_index is not None else range(n)
        states = []
        with StopFlag(rep) as flag, warnings.catch_warnings():
            warnings.simplefilter("always", RuntimeWarning)
            warnings.showwarning = warning_printer(rep)
            for i in idx:
                st = sw.run_point(
                    out, spec, i, log=rep.log, should_stop=flag, callbacks=run_callbacks(rep)
                )
                states.append(st)
                if st == "interrupted":
                    return 128 + (flag.signum or signal.SIGINT)
        done = sum(st in ("complete", "skipped") for st in states)
        rep.log(
            f"jaxcrack sweep: {done} of {len(states)} point(s) complete "
            f"({states.count('skipped')} skipped as already complete, "
            f"{len(states) - done} failed) in {time.perf_counter() - t0:.1f} s; {out}"
        )
        return 0 if done == len(states) else 1
    progress = (sys.stderr.isatty() and not args.quiet) if args.progress is None else args.progress
    try:
        report = sw.run_sweep(
            out,
            spec,
            scheduler=args.scheduler,
            workers=args.workers,
            retries=args.retries,
            progress=progress,
            log=rep.log,
        )
    except KeyboardInterrupt:
        print(
            "jaxcrack sweep: interrupted; complete points keep their markers and unfinished runs "
            "their checkpoints. Rerun the same command to continue.",
            file=sys.stderr,
        )
        return 130
    ran = report.complete - report.skipped
    line = (
        f"jaxcrack sweep: {report.complete} of {report.n_points} points complete ({ran} computed "
        f"now, {report.skipped} skipped as already complete), {len(report.failed)} failed, in "
        f"{time.perf_counter() - t0:.1f} s; results in {out}"
    )
    if report.failed:
        print(line, file=sys.stderr)
        for i, why in sorted(report.failed.items()):
            print(f"  point {i}: {why}", file=sys.stderr)
        print("rerun the same command to retry them (complete points are skipped)", file=sys.stderr)
        return 1
    rep.log(line)
    return 0


def cmd_summarize(args) -> int:
    formats = _formats(args.formats)
    if args.x0_max is not None and not (args.x0_max > 0 and math.isfinite(args.x0_max)):
        raise UsageError(f"x0-max must be > 0, got {args.x0_max}")
    setup_process()
    from .sweep import summarize

    csv_path, figs, rows = summarize(args.dir, out=args.out, x0_max=args.x0_max, formats=formats)
    rep = Reporter(quiet=args.quiet, progress=False)
    n_ok = sum(r["status"] == "complete" for r in rows)
    rep.log(f"jaxcrack summarize: {len(rows)} points ({n_ok} complete) -> {csv_path}")
    for r in rows:
        rep.log(
            f"  {r['index']!s:>4} {r['hash']} {r['status']:8s} K={r['K']:g} G={r['G']:g} "
            f"dgamma={r['dgamma']:g} Gamma={r['Gamma']:.4g} alpha'={r['alpha_prime']:.3f} "
            f"+- {r['alpha_prime_err']:.3f}"
        )
    rep.log(f"figures: {', '.join(str(f) for f in figs if f.suffix == '.png') or figs}")
    return 0


_NEGATIVE_NUMBER = re.compile(r"-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|-inf|-nan", re.IGNORECASE)


def cmd_calibrate(args) -> int:
    formats = _formats(args.formats)
    from .calibrate import CALIBRATION_FILE, fit_dir

    cal, _, written = fit_dir(
        args.dir,
        args.K0,
        args.G0,
        out=args.out,
        profile_n=args.profile,
        figure=not args.no_figure,
        formats=formats,
        fit_dgamma=args.fit_dgamma,
        dgamma0=args.dgamma0,
        n_events=args.events,
        solver=args.solver,
        max_iter=args.max_iter,
        progress=args.progress,
    )
    if args.json:
        print(json.dumps(json.loads(Path(written[0]).read_text()), indent=2))
        return 0 if cal.converged else 1
    print(cal.summary(title=f"calibration of {args.dir}"))
    print(f"wrote {', '.join(str(f) for f in written)}")
    if not cal.converged:
        print(
            f"jaxcrack calibrate: warning: not converged ({cal.message}); see {CALIBRATION_FILE}",
            file=sys.stderr,
        )
        return 1
    return 0


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--dp -1e-6`` as ``--dp=-1e-6``: argparse takes a value that starts with '-' and is
    not a plain decimal for an option, so the range check would never see it."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        if a.startswith("--") and "=" not in a and nxt and _NEGATIVE_NUMBER.fullmatch(nxt):
            out.append(f"{a}={nxt}")
            i += 2
        else:
            out.append(a)
            i += 1
    return out


def main(argv=None) -> int:
    """Entry point of the ``jaxcrack`` command; returns the exit code."""
    ap = build_parser()
    args = ap.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    cmd = f"{PROG} {args.command}"
    handlers = {
        "run": cmd_run,
        "resume": cmd_resume,
        "plot": cmd_plot,
        "info": cmd_info,
        "demo": cmd_demo,
        "sweep": cmd_sweep,
        "summarize": cmd_summarize,
        "calibrate": cmd_calibrate,
    }
    try:
        setup_process()  # every command works in float64 (the sweep specs compute onset pressures)
        return handlers[args.command](args)
    except KeyboardInterrupt:
        print(
            f"{cmd}: aborted; the newest checkpoint is kept (resume with `jaxcrack resume`)",
            file=sys.stderr,
        )
        return 130
    except BrokenPipeError:  # the reader of our output went away (`jaxcrack info D | head`)
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes stdout
        except (OSError, ValueError, AttributeError):
            pass
        return 128 + signal.SIGPIPE
    except ValueError as exc:  # invalid input (RunDirError is one)
        print(f"{cmd}: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:
        print(f"{cmd}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        if os.environ.get("JAXCRACK_DEBUG"):
            raise
        return 1


def console_main() -> None:  # pragma: no cover - the installed script
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
