"""The ``jaxcrack`` command line: ``run``, ``resume``, ``plot``, ``info``, ``demo``, ``sweep`` and
``summarize``.

Exit codes: 0 success; 2 invalid input (the message names the parameter), including a run
directory that cannot be used as asked; 1 a failed run (the message names the event and the
reason; the last good state is checkpointed); 130 / 143 a run stopped by SIGINT / SIGTERM at an
event boundary (checkpoint written; continue it with ``jaxcrack resume DIR``).

JAX is imported only by the commands that need it, so ``--help`` and option errors are fast.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import signal
import sys
import time
import warnings
from pathlib import Path

__all__ = ["main", "build_parser", "RUN_KEYS", "DEFAULTS", "load_config"]

PROG = "jaxcrack"

# key: (type, default, help). The keys are the --options (with '-' for '_') and the TOML keys.
RUN_KEYS = {
    "nx": (int, 24, "vertex rows, the depth direction (>= 3)"),
    "ny": (int, 24, "vertex columns, the periodic direction (>= 3)"),
    "K": (float, 1e4, "scaled bulk coefficient K~ (> 0)"),
    "G": (float, 1e3, "scaled rigidity G~ (>= 0)"),
    "dgamma": (float, 1e-3, "half-width of the uniform gamma disorder, in (0, 1)"),
    "nu": (float, 2.0, "exponent of the homogeneous elasticity (> 1)"),
    "b": (float, 1e4, "smoothing constant of g(x) (> 0)"),
    "dp": (float, None, "pressure step (> 0); default dgamma/500"),
    "seed": (int, 0, "seed of the gamma disorder (>= 0)"),
    "gamma_file": (str, None, "gamma from a .npy/.npz/text file instead of --seed"),
    "stop_depth": (float, 0.5, "stop once X_max >= this fraction of H, in (0, 1]; 'none' = off"),
    "stop_dry_fraction": (float, None, "stop once the dry fraction reaches this, in (0, 1]"),
    "max_events": (int, None, "stop after this many flips (>= 1)"),
    "p_max": (float, None, "stop when p would exceed this; default p_onset + 20 dgamma"),
    "solver": (str, "auto", "relaxation solver: auto, lbfgs, jaxopt-lbfgs, jaxopt-ncg, ..."),
    "gtol": (float, 1e-9, "relaxation tolerance on max |dJ/du| (> 0)"),
    "maxiter": (int, None, "iteration cap per relaxation (>= 1); default: the solver's"),
    "snapshot_every": (int, None, "snapshot every this many events; default: ~4 along a crack"),
    "on_nonconvergence": (str, "warn", "warn, stop or raise when a relaxation does not converge"),
    "start": (str, "onset", "onset (start just below the analytic onset) or zero (from p = 0)"),
    "checkpoint_every": (int, 50, "checkpoint every this many events (>= 1)"),
    "checkpoint_seconds": (float, 60.0, "... or after this many seconds (> 0)"),
    "keep_checkpoints": (int, 2, "number of newest checkpoints kept (>= 2)"),
    "out": (str, None, "run directory; default runs/<date>-<time>-<nx>x<ny>"),
}
DEFAULTS = {k: v[1] for k, v in RUN_KEYS.items()}
_OPTIONAL = {k for k, v in RUN_KEYS.items() if v[1] is None} | {"stop_depth"}
_CHOICES = {
    "on_nonconvergence": ("warn", "stop", "raise"),
    "start": ("onset", "zero"),
}
_CADENCE = ("checkpoint_every", "checkpoint_seconds", "keep_checkpoints")


class UsageError(ValueError):
    """Invalid input found by the command line itself (exit code 2)."""


class _Unset:
    def __repr__(self):
        return "none"


NONE = _Unset()  # an explicit 'none' on the command line or in the config file


def _typed(kind, key):
    def parse(text):
        if key in _OPTIONAL and str(text).lower() in ("none", "off"):
            return NONE
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"invalid {kind.__name__} value {text!r}"
                + (" (or 'none')" if key in _OPTIONAL else "")
            ) from None

    parse.__name__ = kind.__name__
    return parse


def _add_run_options(ap, *, keys=None, for_resume=False):
    g_lat = ap.add_argument_group("lattice and disorder")
    g_mod = ap.add_argument_group("model parameters (the paper's scaled units)")
    g_run = ap.add_argument_group("stop conditions, solver and snapshots")
    g_ck = ap.add_argument_group("checkpoints")
    groups = {
        "nx": g_lat,
        "ny": g_lat,
        "seed": g_lat,
        "gamma_file": g_lat,
        "K": g_mod,
        "G": g_mod,
        "dgamma": g_mod,
        "nu": g_mod,
        "b": g_mod,
        "dp": g_mod,
        **{k: g_ck for k in _CADENCE},
    }
    for key in keys or RUN_KEYS:
        kind, default, text = RUN_KEYS[key]
        if key == "out":
            continue
        grp = groups.get(key, g_run)
        flag = "--" + key.replace("_", "-")
        shown = "" if for_resume else f" [default: {default}]"
        if for_resume:
            text = "must equal the run's value (checked)"
        kw = dict(default=None, type=_typed(kind, key), metavar=key.upper(), help=text + shown)
        if key in _CHOICES:
            kw["choices"] = _CHOICES[key]
            kw.pop("metavar")
        grp.add_argument(flag, **kw)


def _add_output_options(ap):
    ap.add_argument("--quiet", "-q", action="store_true", help="print errors only")
    ap.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar on stderr [default: when stderr is a terminal, unless --quiet]",
    )


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Drying cracks as invasion percolation on a deformable triangular lattice "
            "(S. Kitsunezaki, PRE 87, 052805 (2013)). Exit codes: 0 ok, 2 invalid input, "
            "1 failed run, 130/143 interrupted by SIGINT/SIGTERM (checkpoint written)."
        ),
    )
    from . import __version__

    ap.add_argument("--version", action="version", version=f"jaxcrack {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)

    r = sub.add_parser(
        "run",
        help="run a simulation into a run directory",
        description=(
            "Run one simulation and write its run directory (parameters, gamma, event table, "
            "snapshots, checkpoints). Every option can also be given in a TOML file "
            "(--config) under the same name with '_' or '-'; options on the command line "
            "override the file. 'none' switches an optional stop condition off. SIGINT or "
            "SIGTERM stops at the next event boundary and writes a checkpoint."
        ),
    )
    r.add_argument("--config", metavar="FILE.toml", help="read options from a TOML file")
    r.add_argument("--out", "-o", metavar="DIR", default=None, help=RUN_KEYS["out"][2])
    r.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run files in an existing run directory",
    )
    r.add_argument(
        "--seeds",
        metavar="START:STOP",
        default=None,
        help=(
            "an ensemble: one run directory OUT/seed-<s> per seed (STOP exclusive, or a list "
            "'0,3,7'), run one after another; rerunning the same command skips finished seeds "
            "and resumes unfinished ones"
        ),
    )
    _add_run_options(r)
    _add_output_options(r)

    s = sub.add_parser(
        "resume",
        help="continue an interrupted run",
        description=(
            "Continue the run in DIR from its newest valid checkpoint (a corrupted or truncated "
            "newest checkpoint is skipped). Anything written after that checkpoint is "
            "discarded. Model options, if given, must equal the run's; they are checked, not "
            "changed."
        ),
    )
    s.add_argument("dir", metavar="DIR", help="run directory")
    s.add_argument("--config", metavar="FILE.toml", help="check the run against a TOML file")
    _add_run_options(s, keys=[k for k in RUN_KEYS if k not in _CADENCE], for_resume=True)
    s.add_argument("--checkpoint-every", type=_typed(int, "x"), metavar="N", default=None)
    s.add_argument("--checkpoint-seconds", type=_typed(float, "x"), metavar="T", default=None)
    _add_output_options(s)

    p = sub.add_parser(
        "plot",
        help="make the figures of a run",
        description=(
            "Write the figures of the run in DIR (also an unfinished one): snapshot (Fig. 3 "
            "style), snapshots, drying_curves (Fig. 2), delta_x (Fig. 5), and optionally a "
            "frame sequence and an animated GIF of the snapshots."
        ),
    )
    p.add_argument("dir", metavar="DIR", help="run directory")
    p.add_argument("--out", "-o", metavar="FIGDIR", help="folder for the figures [DIR/figures]")
    p.add_argument("--formats", default="png,pdf", help="comma-separated formats [png,pdf]")
    p.add_argument("--scale", type=float, default=5.0, help="displacement magnification [5]")
    p.add_argument("--frames", action="store_true", help="also frames/frame-NNNN.png")
    p.add_argument("--movie", action="store_true", help="also snapshots.gif (animated)")
    p.add_argument("--quiet", "-q", action="store_true", help="print errors only")

    i = sub.add_parser(
        "info",
        help="print parameters, versions, progress and last state of a run",
        description="Print the parameters, versions, status, checkpoints and last state of DIR.",
    )
    i.add_argument("dir", metavar="DIR", help="run directory")
    i.add_argument("--json", action="store_true", help="machine-readable output")

    d = sub.add_parser(
        "demo",
        help="run a small crack-like case and write its figures",
        description=(
            "Run the demo case (24 x 24, K = 1e4, G = 1e3, dgamma = 1e-3, until X_max >= 0.5: a "
            "crack) into a run directory and write its figures into DIR/figures."
        ),
    )
    d.add_argument("--out", "-o", metavar="DIR", default="demo_out", help="[demo_out]")
    d.add_argument("--nx", type=int, default=24, help="[24]")
    d.add_argument("--ny", type=int, default=24, help="[24]")
    d.add_argument("--seed", type=int, default=0, help="[0]")
    d.add_argument("--max-events", type=int, default=2000, help="[2000]")
    d.add_argument("--solver", default="auto", help="relaxation solver [auto]")
    d.add_argument("--formats", default="png,pdf", help="[png,pdf]")
    d.add_argument("--movie", action="store_true", help="also an animated GIF of the snapshots")
    _add_output_options(d)

    w = sub.add_parser(
        "sweep",
        help="run a parameter sweep (grid or list of points) on dask",
        description=(
            "Run every point of SWEEP.toml ([base] settings, a [grid] of values and/or "
            "[[points]]; see the README, 'Parameter sweeps'). Each point (a parameter set with "
            "its seeds) goes to SWEEP_DIR/points/<hash of its canonical parameters>/, one run "
            "directory per seed; a point is complete when its checksummed marker complete.json "
            "verifies. A rerun skips complete points and resumes partial ones. Runs on a "
            "dask LocalCluster sized to the machine unless --scheduler or --point-index is given. "
            "Exit codes: 0 every point complete, 1 some point failed, 2 invalid input."
        ),
    )
    w.add_argument("spec", metavar="SWEEP.toml", help="sweep specification")
    w.add_argument(
        "--out",
        "-o",
        metavar="SWEEP_DIR",
        default=None,
        help="sweep directory [[sweep] out of the file, else the file name without .toml]",
    )
    g = w.add_mutually_exclusive_group()
    g.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="worker processes of the LocalCluster (one thread each) [the usable cores]",
    )
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="attach to a running dask scheduler (e.g. tcp://host:8786) instead",
    )
    g.add_argument(
        "--point-index",
        type=int,
        default=None,
        metavar="I",
        help="run only point I (0-based, see --dry-run) in this process, without dask "
        "(for job arrays: --point-index $SLURM_ARRAY_TASK_ID)",
    )
    g.add_argument(
        "--serial",
        action="store_true",
        help="run every point in this process, one after another, without dask",
    )
    w.add_argument(
        "--retries",
        type=int,
        default=1,
        metavar="N",
        help="dask retries of a task that raised; a retry resumes its run directory [1]",
    )
    w.add_argument(
        "--dry-run",
        action="store_true",
        help="list the points, their directories and states; run nothing",
    )
    _add_output_options(w)

    z = sub.add_parser(
        "summarize",
        help="one CSV row per sweep point, and the alpha' figures",
        description=(
            "Write SWEEP_DIR/summary.csv with one row per point (parameters, Gamma, onset "
            "pressure, alpha' with its standard error from the seed-averaged Delta X, final dry "
            "fraction, events, compute time) and the figures alpha_vs_inverse_G (Fig. 6 style) "
            "and alpha_vs_Gamma (Fig. 7 style) into SWEEP_DIR/figures. Unfinished points are "
            "summarised from what they hold (status column)."
        ),
    )
    z.add_argument("dir", metavar="SWEEP_DIR", help="sweep directory")
    z.add_argument("--out", "-o", metavar="DIR", help="folder for summary.csv and figures/")
    z.add_argument(
        "--x0-max",
        type=float,
        default=None,
        metavar="X",
        help="alpha' fit window 0 < X_0 < X [the [sweep] x0_max of the sweep, else 1]",
    )
    z.add_argument("--formats", default="png,pdf", help="comma-separated formats [png,pdf]")
    z.add_argument("--quiet", "-q", action="store_true", help="print errors only")
    return ap


# --------------------------------------------------------------------------------------------
# Options: defaults < config file < command line
# --------------------------------------------------------------------------------------------


def load_config(file) -> dict:
    """Options from a TOML file (flat keys as in :data:`RUN_KEYS`, '-' or '_'); the string
    ``"none"`` switches an optional setting off. Raises :class:`UsageError` naming the key."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        with open(file, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as exc:
        raise UsageError(f"config file {file} cannot be read: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"config file {file} is not valid TOML: {exc}") from exc
    out = {}
    for k, v in raw.items():
        key = k.replace("-", "_")
        if key not in RUN_KEYS:
            raise UsageError(
                f"config file {file}: unknown key {k!r}; known keys: {', '.join(RUN_KEYS)}"
            )
        try:
            out[key] = _config_value(key, v)
        except UsageError as exc:
            raise UsageError(f"config file {file}: {exc}") from None
    return out


def _config_value(key, v):
    """A TOML value of the option ``key`` typed as in :data:`RUN_KEYS` (``NONE`` for 'none'
    where the option is optional); :class:`UsageError` naming the key otherwise. Shared by
    config files and sweep files."""
    kind = RUN_KEYS[key][0]
    if isinstance(v, str) and v.lower() in ("none", "off") and key in _OPTIONAL:
        return NONE
    ok = (
        (kind is int and isinstance(v, int) and not isinstance(v, bool))
        or (kind is float and isinstance(v, (int, float)) and not isinstance(v, bool))
        or (kind is str and isinstance(v, str))
    )
    if not ok:
        raise UsageError(f"{key} must be a{'n' if kind is int else ''} {kind.__name__}, got {v!r}")
    if key in _CHOICES and v not in _CHOICES[key]:
        raise UsageError(f"{key} must be one of {', '.join(_CHOICES[key])}, got {v!r}")
    return float(v) if kind is float else v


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


def default_snapshot_every(nx: int, stop_depth, max_events) -> int:
    """About four snapshots along a straight crack to ``stop_depth`` (2 cells per row)."""
    expected = max(1.0, 2.0 * (nx - 1) * (1.0 if stop_depth is None else stop_depth))
    if max_events is not None:
        expected = min(expected, max_events)
    return max(1, int(expected // 4))


# --------------------------------------------------------------------------------------------
# Terminal output
# --------------------------------------------------------------------------------------------


class _Reporter:
    """Progress bar (tqdm, stderr) and log lines (stdout) for one run."""

    def __init__(self, *, quiet, progress, total=None, initial=0, dgamma=1.0):
        self.quiet = quiet
        show = (sys.stderr.isatty() and not quiet) if progress is None else bool(progress)
        self.bar = None
        self.dgamma = dgamma
        self.n_warn = 0
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=total,
                initial=initial,
                unit="event",
                desc=PROG,
                dynamic_ncols=True,
                file=sys.stderr,
            )

    def log(self, text):
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.write(text, file=sys.stdout)
        else:
            print(text, flush=True)

    def warn(self, text):
        self.n_warn += 1
        if self.n_warn > 20:
            if self.n_warn == 21:
                text = "further warnings are counted in run.json (n_nonconverged), not printed"
            else:
                return
        if self.bar is not None:
            self.bar.write(f"warning: {text}", file=sys.stderr)
        else:
            print(f"warning: {text}", file=sys.stderr, flush=True)

    def on_event(self, ev, runner):
        self.last, self.last_index = ev.record, ev.index
        if self.bar is not None:
            from .invasion import progress_fields

            self.bar.update(1)
            self.bar.set_postfix(progress_fields(ev.record, runner.params), refresh=False)

    def on_snapshot(self, snap, path):
        r = getattr(self, "last", None)
        obs = ""
        if r is not None and snap.event == int(getattr(self, "last_index", -2)) + 1:
            obs = f", dry fraction {float(r.dry_fraction):.4f}, X_max {float(r.X_max):.3f}"
        self.log(
            f"snapshot after event {snap.event}: p = {snap.p:.9g}, (p-1)/dgamma = "
            f"{(snap.p - 1) / self.dgamma:.4f}{obs} -> {path.parent.name}/{path.name}"
        )

    def on_checkpoint(self, n, path):
        if self.bar is None:  # with a bar the count is visible; keep logs short
            self.log(f"checkpoint after {n} events -> {path.parent.name}/{path.name}")

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class _StopFlag:
    """SIGINT/SIGTERM set a flag checked at event boundaries; a second SIGINT aborts."""

    def __init__(self, report):
        self.signum = None
        self.report = report
        self.old = {}

    def __call__(self) -> bool:
        return self.signum is not None

    def _handler(self, signum, frame):
        if self.signum is not None:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.signum = signum
        name = signal.Signals(signum).name
        self.report.log(
            f"{name}: stopping at the next event boundary and writing a checkpoint "
            "(Ctrl-C again aborts without one)"
        )

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, h in self.old.items():
            signal.signal(sig, h)


def _setup_jax():
    import jax

    jax.config.update("jax_enable_x64", True)


def _callbacks(rep):
    from .io import Callbacks

    return Callbacks(
        on_event=rep.on_event,
        on_snapshot=rep.on_snapshot,
        on_checkpoint=rep.on_checkpoint,
        on_message=lambda text: rep.warn(text) if text.startswith("warning") else rep.log(text),
    )


def _warning_printer(rep):
    def show(message, category, filename, lineno, file=None, line=None):
        rep.warn(str(message))

    return show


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


def _model_inputs(opts):
    """Lattice, params, gamma and gamma source from merged options (ValueError on bad input)."""
    import jaxcrack as jc

    from .io import load_gamma_file

    lattice = jc.TriangularLattice(opts["nx"], opts["ny"])
    params = jc.Params(
        opts["K"], opts["G"], opts["dgamma"], nu=opts["nu"], b=opts["b"], dp=opts["dp"]
    )
    if opts.get("gamma_file"):
        gfile = Path(opts["gamma_file"]).resolve()
        gamma = load_gamma_file(gfile, lattice)
        source = {"file": str(gfile)}
    else:
        gamma = jc.random_gamma(opts["seed"], lattice, opts["dgamma"])
        source = {"seed": int(opts["seed"]), "generator": "jax.random.uniform (random_gamma)"}
    return lattice, params, gamma, source


def _sim_options(opts):
    from .io import RUN_OPTIONS

    return {k: opts[k] for k in RUN_OPTIONS}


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
    _setup_jax()
    from . import analytic
    from .io import simulate_to_dir

    lattice, params, gamma, source = _model_inputs(opts)
    rep = _Reporter(
        quiet=args.quiet, progress=args.progress, total=opts["max_events"], dgamma=opts["dgamma"]
    )
    try:
        import numpy as np

        gmin = float(np.min(np.asarray(gamma)[lattice.top_cells]))
        if analytic.air_invades(float(params.K), float(params.G), gmin, params.nu):
            pc = float(
                analytic.onset_pressure(
                    float(params.K), float(params.G), nu=params.nu, gamma_min=gmin
                )
            )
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
        with _StopFlag(rep) as flag, warnings.catch_warnings():
            warnings.simplefilter("always", RuntimeWarning)
            warnings.showwarning = _warning_printer(rep)
            outcome = simulate_to_dir(
                out,
                lattice,
                gamma,
                params,
                gamma_source=source,
                **_sim_options(opts),
                checkpoint_every=opts["checkpoint_every"],
                checkpoint_seconds=opts["checkpoint_seconds"],
                keep_checkpoints=opts["keep_checkpoints"],
                overwrite=getattr(args, "overwrite", False),
                label=label,
                should_stop=flag,
                callbacks=_callbacks(rep),
            )
    finally:
        rep.close()
    args._outcome = outcome
    return _finish(outcome, rep, cmd, flag)


def cmd_resume(args) -> int:
    keys = [k for k in RUN_KEYS if k not in _CADENCE and k != "out"]
    conf = load_config(args.config) if args.config else {}
    expect = {}
    for key in keys:
        v = getattr(args, key, None)
        if v is None:
            v = conf.get(key)
        if v is not None and key not in ("seed", "gamma_file"):
            expect[key] = None if v is NONE else v
    _setup_jax()
    from .io import check_expected, read_manifest, resume_dir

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
    if m.get("status") == "finished":
        print(f"jaxcrack resume: {path} is already finished ({m.get('n_events')} events)")
        return 0
    rep = _Reporter(
        quiet=args.quiet,
        progress=args.progress,
        total=m["options"].get("max_events"),
        initial=int(m.get("n_events") or 0),
        dgamma=float(m["params"]["dgamma"]),
    )
    try:
        rep.log(f"jaxcrack resume: {path} (status {m.get('status')}, {m.get('n_events')} events)")
        with _StopFlag(rep) as flag, warnings.catch_warnings():
            warnings.simplefilter("always", RuntimeWarning)
            warnings.showwarning = _warning_printer(rep)
            outcome = resume_dir(
                path,
                expect=expect,
                checkpoint_every=args.checkpoint_every,
                checkpoint_seconds=args.checkpoint_seconds,
                should_stop=flag,
                callbacks=_callbacks(rep),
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
    from .io import load_run
    from .plot import save_run_figures

    res = load_run(path, on_message=rep.warn)
    paths = save_run_figures(res, folder, formats=formats, scale=scale, frames=frames, movie=movie)
    rep.log(f"wrote {len(paths)} figure files to {folder}")
    return res, paths


def cmd_plot(args) -> int:
    formats = _formats(args.formats)
    if not (args.scale > 0 and math.isfinite(args.scale)):
        raise UsageError(f"scale must be > 0, got {args.scale}")
    _setup_jax()
    path = Path(args.dir)
    folder = Path(args.out) if args.out else path / "figures"
    rep = _Reporter(quiet=args.quiet, progress=False)
    from .io import read_manifest

    read_manifest(path)
    _plot_dir(path, folder, formats, args.scale, args.frames, args.movie, rep)
    return 0


def cmd_info(args) -> int:
    from .io import run_summary

    s = run_summary(args.dir)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    m = s["manifest"]
    p = m["params"]
    o = m["options"]
    v = m["versions"]
    lat = m["lattice"]
    lines = [
        f"run directory  {s['path']}" + (f"  (label: {m['label']})" if m.get("label") else ""),
        f"status         {m['status']}"
        + (f", stop reason {m['stop_reason']}" if m["status"] != "running" else "")
        + (f"; error: {m['error']}" if m.get("error") else ""),
        f"lattice        {lat['nx']} x {lat['ny']} vertices ({2 * lat['ny'] * (lat['nx'] - 1)} "
        "cells)",
        "parameters     "
        + ", ".join(f"{k} = {p[k]:g}" for k in ("K", "G", "dgamma", "nu", "b"))
        + f", dp = {p['dp']:.6g}",
        f"gamma          {json.dumps(m['gamma'].get('source'))}, sha256 "
        f"{m['gamma']['sha256'][:16]}...",
        "options        " + ", ".join(f"{k} = {o[k]}" for k in o if o[k] is not None),
        f"versions       jaxcrack {v.get('jaxcrack')}, jax {v.get('jax')}, jaxlib "
        f"{v.get('jaxlib')}, numpy {v.get('numpy')}, x64 {v.get('x64')}, backend "
        f"{v.get('backend')}",
        f"created        {m.get('created')}, updated {m.get('updated')}, "
        f"{len(m.get('sessions', []))} session(s), compute {m.get('wall_time_s', 0):.1f} s",
    ]
    ck = ", ".join(
        f"{c['n_events']} ({'ok' if c['valid'] else 'CORRUPT'})" for c in s["checkpoints"]
    )
    lines.append(f"checkpoints    after events: {ck or 'none'}")
    lines.append(
        f"snapshots      {len(s['snapshots'])} (after events {s['snapshots'][:8]}"
        + (" ...)" if len(s["snapshots"]) > 8 else ")")
    )
    st = s["state"]
    if st is not None:
        lines.append(
            f"last state     {st['n_events']} events, p = {st['p']:.9g}, (p-1)/dgamma = "
            f"{st['(p-1)/dgamma']:.4f}, dry fraction {st['dry_fraction']:.4f}, X_max "
            f"{st['X_max']:.3f}, X_0 {st['X_0']:.4f}, all converged {st['all_converged']}"
        )
    else:
        lines.append("last state     no valid checkpoint")
    print("\n".join(lines))
    return 0


def cmd_demo(args) -> int:
    from .io import MANIFEST, read_manifest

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
    rep = _Reporter(quiet=args.quiet, progress=False)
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
    from .io import MANIFEST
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
    rep = _Reporter(quiet=args.quiet, progress=False)
    rep.log(f"jaxcrack run: {len(seeds)} seeds ({args.seeds}) -> {base}/seed-<s>")
    codes = {}
    for s in seeds:
        out = base / seed_dir_name(s)
        if (out / MANIFEST).exists() and not args.overwrite:
            keys = [k for k in RUN_KEYS if k not in _CADENCE and k not in ("out", "gamma_file")]
            ns = argparse.Namespace(
                dir=str(out),
                config=None,
                quiet=args.quiet,
                progress=args.progress,
                checkpoint_every=None,
                checkpoint_seconds=None,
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
    rep = _Reporter(quiet=args.quiet, progress=False)
    if args.dry_run:
        print(f"{n} points -> {out}")
        for p in spec.points:
            state = sw.marker_state(sw.point_dir(out, p), p)[0]
            state = {"absent": "pending", "invalid": "invalid marker"}.get(state, state)
            print(f"{p.index:4d}  {p.hash}  {state:8s}  {p.describe()}")
        return 0
    t0 = time.perf_counter()
    if args.point_index is not None or args.serial:
        _setup_jax()
        sw.write_listing(out, spec)
        idx = [args.point_index] if args.point_index is not None else range(n)
        states = []
        with _StopFlag(rep) as flag, warnings.catch_warnings():
            warnings.simplefilter("always", RuntimeWarning)
            warnings.showwarning = _warning_printer(rep)
            for i in idx:
                st = sw.run_point(
                    out, spec, i, log=rep.log, should_stop=flag, callbacks=_callbacks(rep)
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
    _setup_jax()
    from .sweep import summarize

    csv_path, figs, rows = summarize(args.dir, out=args.out, x0_max=args.x0_max, formats=formats)
    rep = _Reporter(quiet=args.quiet, progress=False)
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


def main(argv=None) -> int:
    """Entry point of the ``jaxcrack`` command; returns the exit code."""
    ap = build_parser()
    args = ap.parse_args(argv)
    cmd = f"{PROG} {args.command}"
    handlers = {
        "run": cmd_run,
        "resume": cmd_resume,
        "plot": cmd_plot,
        "info": cmd_info,
        "demo": cmd_demo,
        "sweep": cmd_sweep,
        "summarize": cmd_summarize,
    }
    try:
        return handlers[args.command](args)
    except KeyboardInterrupt:
        print(
            f"{cmd}: aborted; the newest checkpoint is kept (resume with `jaxcrack resume`)",
            file=sys.stderr,
        )
        return 130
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
