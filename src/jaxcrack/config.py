"""The run settings of the command line and the sweep files: names, types, defaults, TOML.

:data:`RUN_KEYS` lists every setting of ``jaxcrack run`` (the ``--options``, with ``-`` for
``_``, and the keys of a ``--config`` TOML file and of a sweep file) with its type, default and
help text. :func:`load_config` reads a TOML file, :func:`config_value` types one value (the
string ``"none"`` switches an optional setting off, :data:`NONE`), :func:`model_inputs` and
:func:`sim_options` turn merged settings into the inputs of
:func:`jaxcrack.runloop.simulate_to_dir`.
"""

from __future__ import annotations

from pathlib import Path

from .options import P_SEARCHES, RUN_OPTION_NAMES, RunOptions, restored_options

__all__ = [
    "RUN_KEYS",
    "DEFAULTS",
    "OPTIONAL",
    "CHOICES",
    "CADENCE_KEYS",
    "NONE",
    "UsageError",
    "load_config",
    "config_value",
    "default_snapshot_every",
    "model_inputs",
    "sim_options",
]

# key: (type, default, help). The keys are the --options (with '-' for '_') and the TOML keys.
# The run options' defaults are RunOptions' own (the CLI's stop_depth 0.5 is its own choice).
_RUN = RunOptions()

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
    "solver": (str, _RUN.solver, "relaxation solver: auto-current, auto, plbfgs, lbfgs, ..."),
    "gtol": (float, _RUN.gtol, "relaxation tolerance on max |dJ/du| (> 0)"),
    "maxiter": (int, None, "iteration cap per relaxation (>= 1); default: the solver's"),
    "snapshot_every": (int, None, "snapshot every this many events; default: ~4 along a crack"),
    "on_nonconvergence": (
        str,
        _RUN.on_nonconvergence,
        "warn, stop or raise when a relaxation does not converge",
    ),
    "start": (str, _RUN.start, "onset (start just below the analytic onset) or zero (from p = 0)"),
    "p_search": (
        str,
        _RUN.p_search,
        "pressure search between events: step (every grid pressure) or bisect",
    ),
    "checkpoint_every": (int, 50, "checkpoint every this many events (>= 1)"),
    "checkpoint_seconds": (float, 60.0, "... or after this many seconds (> 0)"),
    "keep_checkpoints": (int, 2, "number of newest checkpoints kept (>= 2)"),
    "out": (str, None, "run directory; default runs/<date>-<time>-<nx>x<ny>"),
}
DEFAULTS = {k: v[1] for k, v in RUN_KEYS.items()}
# Settings that 'none' (or 'off') switches off.
OPTIONAL = frozenset({k for k, v in RUN_KEYS.items() if v[1] is None} | {"stop_depth"})
CHOICES = {
    "on_nonconvergence": ("warn", "stop", "raise"),
    "start": ("onset", "zero"),
    "p_search": P_SEARCHES,
}
# The checkpoint cadence: how often a run is saved, not what it computes.
CADENCE_KEYS = ("checkpoint_every", "checkpoint_seconds", "keep_checkpoints")


class UsageError(ValueError):
    """Invalid input found by the command line itself (exit code 2)."""


class _Unset:
    def __repr__(self):
        return "none"


NONE = _Unset()  # an explicit 'none' on the command line or in the config file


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
    except UnicodeDecodeError as exc:
        raise UsageError(f"config file {file} is not UTF-8 text (TOML must be): {exc}") from None
    out, spelled = {}, {}
    for k, v in raw.items():
        key = k.replace("-", "_")
        if key not in RUN_KEYS:
            raise UsageError(
                f"config file {file}: unknown key {k!r}; known keys: {', '.join(RUN_KEYS)}"
            )
        if key in spelled:
            raise UsageError(
                f"config file {file}: {spelled[key]!r} and {k!r} name the same setting; "
                "give it once"
            )
        spelled[key] = k
        try:
            out[key] = config_value(key, v)
        except UsageError as exc:
            raise UsageError(f"config file {file}: {exc}") from None
    return out


def config_value(key, v):
    """A TOML value of the option ``key`` typed as in :data:`RUN_KEYS` (:data:`NONE` for
    'none' where the option is optional); :class:`UsageError` naming the key otherwise. Shared
    by config files and sweep files."""
    kind = RUN_KEYS[key][0]
    if isinstance(v, str) and v.lower() in ("none", "off") and key in OPTIONAL:
        return NONE
    ok = (
        (kind is int and isinstance(v, int) and not isinstance(v, bool))
        or (kind is float and isinstance(v, (int, float)) and not isinstance(v, bool))
        or (kind is str and isinstance(v, str))
    )
    if not ok:
        raise UsageError(f"{key} must be a{'n' if kind is int else ''} {kind.__name__}, got {v!r}")
    if key in CHOICES and v not in CHOICES[key]:
        raise UsageError(f"{key} must be one of {', '.join(CHOICES[key])}, got {v!r}")
    return float(v) if kind is float else v


def default_snapshot_every(nx: int, stop_depth, max_events) -> int:
    """About four snapshots along a straight crack to ``stop_depth`` (2 cells per row)."""
    expected = max(1.0, 2.0 * (nx - 1) * (1.0 if stop_depth is None else stop_depth))
    if max_events is not None:
        expected = min(expected, max_events)
    return max(1, int(expected // 4))


def model_inputs(opts):
    """Lattice, params, gamma and gamma source from merged options (ValueError on bad input)."""
    from .disorder import random_gamma
    from .lattice import TriangularLattice, check_run_memory
    from .params import Params
    from .rundir import load_gamma_file

    check_run_memory(opts["nx"], opts["ny"])  # before the lattice tables are allocated
    lattice = TriangularLattice(opts["nx"], opts["ny"])
    params = Params(opts["K"], opts["G"], opts["dgamma"], nu=opts["nu"], b=opts["b"], dp=opts["dp"])
    if opts.get("gamma_file"):
        gfile = Path(opts["gamma_file"]).resolve()
        gamma = load_gamma_file(gfile, lattice)
        source = {"file": str(gfile)}
    else:
        gamma = random_gamma(opts["seed"], lattice, opts["dgamma"])
        source = {"seed": int(opts["seed"]), "generator": "jax.random.uniform (random_gamma)"}
    return lattice, params, gamma, source


def sim_options(opts) -> dict:
    """The run options (:data:`~jaxcrack.options.RUN_OPTION_NAMES`) of merged options, as the
    keywords of :func:`jaxcrack.runloop.simulate_to_dir` (a sweep point hashed without an
    option of :data:`~jaxcrack.options.OMITTED_AT_DEFAULT` has it at its default)."""
    opts = restored_options(opts)
    return {k: opts[k] for k in RUN_OPTION_NAMES}
