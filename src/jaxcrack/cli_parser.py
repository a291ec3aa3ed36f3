"""The argument parser of the ``jaxcrack`` command line (:func:`build_parser`).

The options of ``run`` and ``resume`` are the settings of :data:`jaxcrack.config.RUN_KEYS`
(``--stop-depth`` for ``stop_depth``); an option not given is ``None``, so that the command can
tell it from the config file's value and the default.
"""

from __future__ import annotations

import argparse

from .config import CADENCE_KEYS, CHOICES, NONE, OPTIONAL, RUN_KEYS
from .options import DEFAULT_SOLVER

__all__ = [
    "PROG",
    "typed_option",
    "add_run_options",
    "add_tunable_option",
    "add_output_options",
    "build_parser",
]

PROG = "jaxcrack"


def typed_option(kind, key):
    """The argparse ``type`` of the option ``key`` of kind ``kind`` ('none'/'off' gives
    :data:`~jaxcrack.config.NONE` where the option is optional)."""

    def parse(text):
        if key in OPTIONAL and str(text).lower() in ("none", "off"):
            return NONE
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"invalid {kind.__name__} value {text!r}"
                + (" (or 'none')" if key in OPTIONAL else "")
            ) from None

    parse.__name__ = kind.__name__
    return parse


def add_run_options(ap, *, keys=None, for_resume=False):
    """The settings ``keys`` (default: all of :data:`~jaxcrack.config.RUN_KEYS` but ``out``) as
    grouped ``--options`` of ``ap``; ``for_resume``: their values are checked, not used."""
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
        **{k: g_ck for k in CADENCE_KEYS},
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
        kw = dict(
            default=None, type=typed_option(kind, key), metavar=key.upper(), help=text + shown
        )
        if key in CHOICES:
            kw["choices"] = CHOICES[key]
            kw.pop("metavar")
        grp.add_argument(flag, **kw)


def add_tunable_option(ap, help_tail: str):
    """``--tunable NAME=VALUE`` (repeatable): a relaxation tunable of
    :data:`~jaxcrack.options.RELAX_TUNABLES`, parsed by the command."""
    from .options import RELAX_TUNABLES

    ap.add_argument(
        "--tunable",
        action="append",
        default=None,
        metavar="NAME=VALUE",
        help=(
            "set a relaxation tunable (repeatable; recorded per session in run.json, not in "
            f"the fingerprint); NAME one of {', '.join(RELAX_TUNABLES)}. {help_tail}"
        ),
    )


def add_output_options(ap):
    """``--quiet`` and ``--progress``."""
    ap.add_argument("--quiet", "-q", action="store_true", help="print errors only")
    ap.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar on stderr [default: when stderr is a terminal, unless --quiet]",
    )


def build_parser() -> argparse.ArgumentParser:
    """The parser of the ``jaxcrack`` command and its subcommands."""
    ap = argparse.ArgumentParser(
        prog=PROG,
        description=(
            "Drying cracks as invasion percolation on a deformable triangular lattice "
            "(S. Kitsunezaki, PRE 87, 052805 (2013)). Exit codes: 0 ok, 2 invalid input, "
            "1 failed run, 130/143 interrupted by SIGINT/SIGTERM (checkpoint written)."
        ),
    )
    from ._version import __version__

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
    add_run_options(r)
    add_tunable_option(r, "Default: the package's defaults (README, 'Choosing a solver').")
    add_output_options(r)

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
    add_run_options(s, keys=[k for k in RUN_KEYS if k not in CADENCE_KEYS], for_resume=True)
    s.add_argument("--checkpoint-every", type=typed_option(int, "x"), metavar="N", default=None)
    s.add_argument("--checkpoint-seconds", type=typed_option(float, "x"), metavar="T", default=None)
    s.add_argument(
        "--keep-checkpoints",
        type=typed_option(int, "x"),
        metavar="N",
        default=None,
        help="keep the newest N (>= 2) checkpoints from now on",
    )
    add_tunable_option(s, "Default: those of the run's last session; given ones change them.")
    from .options import STOP_OPTION_NAMES

    s.add_argument(
        "--stop",
        action="append",
        default=None,
        metavar="NAME=VALUE",
        help=(
            "move a stop condition (repeatable; VALUE 'none' drops it); NAME one of "
            f"{', '.join(STOP_OPTION_NAMES)}. A finished run goes on from its last event; the "
            "events before the old stop are those of a run started with the new one, so the "
            "fingerprint is kept and run.json records the change"
        ),
    )
    add_output_options(s)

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
    d.add_argument("--solver", default=DEFAULT_SOLVER, help=f"relaxation solver [{DEFAULT_SOLVER}]")
    d.add_argument("--formats", default="png,pdf", help="[png,pdf]")
    d.add_argument("--movie", action="store_true", help="also an animated GIF of the snapshots")
    add_output_options(d)

    c = sub.add_parser(
        "calibrate",
        help="fit K and G (optionally dgamma) to an observed run",
        description=(
            "Fit theta = (log K, log G) to the flips of the run in RUN_DIR (a jaxcrack run, or "
            "the hand-written observation.json format of docs/calibration.md) by "
            "Levenberg-Marquardt on the exact implicit derivatives of the next-event pressures "
            "(teacher forcing: the observed flips are replayed). Prints the estimate with its "
            "standard errors and writes calibration.json and the figure calibration.png/.pdf "
            "(misfit contours with the error ellipses, residuals per event)."
        ),
    )
    c.add_argument("dir", metavar="RUN_DIR", help="run directory")
    c.add_argument("--K0", type=float, required=True, help="start value of K (> 0)")
    c.add_argument("--G0", type=float, required=True, help="start value of G (> 0)")
    c.add_argument(
        "--fit-dgamma",
        action="store_true",
        help="also fit dgamma (the normalised disorder (gamma - 1)/dgamma is taken as known)",
    )
    c.add_argument("--dgamma0", type=float, default=None, help="start value of dgamma")
    c.add_argument("--events", type=int, default=None, help="use only the first N flips")
    c.add_argument("--out", "-o", metavar="DIR", help="folder for the outputs [RUN_DIR]")
    c.add_argument(
        "--profile", type=int, default=7, help="misfit profile on an N x N grid, 0 for none [7]"
    )
    c.add_argument("--max-iter", type=int, default=30, help="Levenberg-Marquardt iterations [30]")
    c.add_argument("--solver", default=DEFAULT_SOLVER, help=f"relaxation solver [{DEFAULT_SOLVER}]")
    c.add_argument("--formats", default="png,pdf", help="figure formats [png,pdf]")
    c.add_argument("--no-figure", action="store_true", help="write calibration.json only")
    c.add_argument("--json", action="store_true", help="print the record as JSON")
    c.add_argument("--progress", action="store_true", help="progress bars on stderr")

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
    add_output_options(w)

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
