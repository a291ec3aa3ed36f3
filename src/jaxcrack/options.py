"""Options objects: every tunable of a relaxation and of a run, validated once, hashable.

:class:`RelaxOptions` holds everything that changes the traced code of a relaxation (the solver
name, its tolerance and iteration cap, and the constants of the ``auto`` composition and of the
line search). It is a frozen dataclass, so it is the static argument of every jitted function
and part of each compile-cache key: changing a field compiles anew, and nothing is read from
module globals at trace time.

:class:`RunOptions` holds the ten options that define a run (they enter a run directory's
fingerprint, :mod:`jaxcrack.rundir`). :func:`jaxcrack.simulate`, :func:`jaxcrack.simulate_batch`,
the :class:`~jaxcrack.invasion.Runner`, the run directories, the sweeps and the command line all
build one of these at once from their keyword arguments, so each default is written here only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._checks import check_positive, check_range

__all__ = [
    "SOLVERS",
    "DEFAULT_SOLVER",
    "LINEAR_SOLVERS",
    "P_SEARCHES",
    "OMITTED_AT_DEFAULT",
    "stored_options",
    "restored_options",
    "DEFAULT_GTOL",
    "DEFAULT_MAXITER",
    "RelaxOptions",
    "RunOptions",
    "run_options_of",
    "RUN_ARGS_DOC",
    "relax_options_of",
    "RELAX_TUNABLES",
    "tunables_of",
    "with_tunables",
    "parse_tunable",
    "parse_tunables",
    "parse_stop",
    "RUN_OPTION_NAMES",
    "STOP_OPTION_NAMES",
    "current_options",
    "stop_changes",
    "ON_NONCONVERGENCE",
    "STARTS",
]

# The names of the solver registry (jaxcrack.solvers.REGISTRY has exactly these keys).
SOLVERS = (
    "auto",
    "plbfgs",
    "newton",
    "newton-tr",
    "plbfgs-strip",
    "plbfgs-restart",
    "auto-current",
    "lbfgs",
    "jaxopt-lbfgs",
    "jaxopt-ncg",
    "optax-lbfgs",
)
# The solver of every relaxation unless one is named. "auto-current" since session 25: on
# 8 seeds of each 32x32 case of issue 11, run to a dry fraction of 0.3, whole runs were 5-8x
# faster than with "auto", with fewer evaluations per flip in every dry-fraction band and no
# relaxation unconverged, and the runs' statistics agreed (docs/benchmarks.md, "The default
# solver, and seed ensembles"). Runs and run directories record their solver, so those made
# with "auto" keep it when resumed.
DEFAULT_SOLVER = "auto-current"
# max_n |dJ~/du_n| at which a relaxation has converged; docs/convergence.md justifies 1e-9.
DEFAULT_GTOL = 1e-9
DEFAULT_MAXITER = 20000
ON_NONCONVERGENCE = ("warn", "raise", "stop")
# How the step finds the next unstable grid pressure (RunOptions.p_search).
P_SEARCHES = ("step", "bisect")
# The direct solvers of the Newton direction (RelaxOptions.linear_solver).
LINEAR_SOLVERS = ("superlu", "blockchol")
STARTS = ("onset", "zero")


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _plain(v):
    """NumPy scalars as Python scalars (JSON and hashing see the same value)."""
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


# The integer tunables of RelaxOptions with their least valid value.
_RELAX_COUNTS = (
    ("crawl_refresh", 0),
    ("crawl_lowrank", 0),
    ("crawl_patience", 1),
    ("current_memory", 1),
    ("refresh_every", 0),
)


@dataclasses.dataclass(frozen=True)
class RelaxOptions:
    """How one relaxation (procedure P1) is solved.

    solver: one of :data:`SOLVERS` (default :data:`DEFAULT_SOLVER`). gtol: stop when
    ``max_n |dJ~/du_n| <= gtol`` (an absolute force per vertex, units ``v_w p_gamma`` per cell
    edge). maxiter: iteration cap (``None``: :data:`DEFAULT_MAXITER`). auto_switch: L-BFGS
    iterations of the first stage of ``auto`` and ``auto-current`` before it hands over to
    Newton. descent_line_search: the in-house L-BFGS line search also tests the
    energy decrease (Armijo); ``False`` restores the derivative-only search (scripts/
    s3_diagnosis.py compares them). armijo_ftol: the Armijo slack relative to ``1 + |J~|``,
    about 1000x the rounding error of ``J~`` at 40x40. stiffness_ridge: the ridge of every
    block-Cholesky factorisation (``"auto-current"``'s preconditioner, the ``"blockchol"``
    Newton direction), relative to the largest diagonal entry of the current stiffness (it
    makes the zero-stiffness directions of expanded dry cells invertible). linear_solver: how the
    projected-Newton stages (``"newton"``, and stage 2 of ``"auto"`` and ``"auto-current"``)
    solve for their direction, one of :data:`LINEAR_SOLVERS`: ``"superlu"`` (default) SciPy's
    sparse LU on the host through ``jax.pure_callback`` (vmapped lane by lane; a program with it
    is never written to the persistent compilation cache); ``"blockchol"`` the block-tridiagonal
    Cholesky of :mod:`jaxcrack.blockchol`, pure JAX, so the step is one XLA program that the
    cache keeps, that vmaps without a host round trip and that runs on a GPU. It factors with
    the ridge ``stiffness_ridge`` (1e-8; at SuperLU's 1e-10 the factorisation can lose
    definiteness) and then solves SuperLU's system by CG preconditioned with that factorisation
    (:func:`jaxcrack.blockchol.refined_solve`). Not the default yet: its CG steps cost wall time
    (docs/benchmarks.md, "Newton direction"). crawl_refresh: ``"auto-current"`` rebuilds its
    current-stiffness preconditioner at the state reached after this many consecutive L-BFGS
    steps shorter than 1e-3 of the quasi-Newton step (``0``: only where the L-BFGS stalls, as
    before; docs/benchmarks.md, "Refreshing the current stiffness when L-BFGS crawls").
    crawl_lowrank: ``"auto-current"``'s first and last stages keep their factorisation where
    only cells that were expanded past the band of g when it was made (zero stiffness there)
    have re-entered the band, and correct it by rank-one terms of their element blocks (at
    most this many terms, 3 per cell; ``0``: refactor at every rebuild, as before;
    docs/benchmarks.md, "Low-rank updates of the current stiffness"). Under ``vmap`` both
    branches of the choice run, so it pays only in single-lane relaxations.
    crawl_patience: ``"auto-current"``'s last stage stops after this many consecutive rounds
    (one L-BFGS run between two rebuilds of the operator) that lower neither max|grad| nor
    J~, going on from where each such round ended, and returns the last state that lowered
    one (``1``: stop at the first such round, as before session 15; 3 left 1 of 3 replayed
    late 80x80 flips unconverged where 10 converged it). A relaxation that
    converges with ``1`` is unchanged to the bit; one that ended unconverged at such a round
    goes on (docs/benchmarks.md, "Unconverged late relaxations: patience in the last
    stage"). current_memory: the L-BFGS curvature pairs of ``"auto-current"``'s first and
    last stages (its Newton stage and current-stiffness rescue, shared with ``"auto"``, and
    every other L-BFGS keep :data:`jaxcrack.lbfgs.MEMORY`, 10). 50 (10 before session 16)
    made whole 32x32 runs 1.04-1.10x faster and 51 late 80x80 flips 1.22x, with the same
    flip candidates (docs/benchmarks.md, "L-BFGS memory of the current-stiffness stages").
    contact_window: the current-stiffness operators of ``"auto-current"`` (and of the rescue
    stage it shares with ``"auto"``) give a cell expanded just past the band of g
    (``1 < b tr U < 1 + contact_window``, where the energy has no stiffness) the element block
    it has just inside the band (``b tr U = 0.999``, deviator kept): the stiffness of a
    contact about to close. Only the operator changes, never the energy or gtol, so the
    relaxed state is a minimum of J~ as before. ``0`` (the default) is bitwise the code
    without it (docs/benchmarks.md, "Contacts in the operator"). Measured on 20 late 80x80
    flips, 0.001 (only the contacts at the kink) paid best, and 1 lost on half of them
    (docs/benchmarks.md, "Contacts in the operator, continued").
    refresh_every: ``"auto-current"``'s first and last stages also rebuild their operator
    after this many L-BFGS iterations since the last rebuild (``0``, the default: only where
    the L-BFGS stalls or crawls, bitwise the code without it). Late in a run the steps can stay
    long while max|grad| falls slowly, so the crawl rule never fires and the warm start's
    operator serves a whole relaxation of thousands of iterations. Measured with 100, 250
    and 500 on late 80x80 flips, it did not pay: more factorisations and more relaxations at
    their budget (docs/benchmarks.md, "Contacts in the operator, continued").
    """

    solver: str = DEFAULT_SOLVER
    gtol: float = DEFAULT_GTOL
    maxiter: int | None = None
    auto_switch: int = 1000
    descent_line_search: bool = True
    armijo_ftol: float = 1e-11
    stiffness_ridge: float = 1e-8
    linear_solver: str = "superlu"
    crawl_refresh: int = 10
    crawl_lowrank: int = 0
    crawl_patience: int = 10
    current_memory: int = 50
    contact_window: float = 0.0
    refresh_every: int = 0

    def __post_init__(self):
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(
                f"linear_solver must be one of {LINEAR_SOLVERS}, got {self.linear_solver!r}"
            )
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        g = self.gtol
        if not (isinstance(g, (int, float, np.integer, np.floating)) and g > 0):
            raise ValueError(f"gtol must be a float > 0, got {g!r}")
        object.__setattr__(self, "gtol", float(g))
        if self.maxiter is not None:
            if not _is_int(self.maxiter) or self.maxiter < 1:
                raise ValueError(f"maxiter must be an integer >= 1, got {self.maxiter!r}")
            object.__setattr__(self, "maxiter", int(self.maxiter))
        if not _is_int(self.auto_switch) or self.auto_switch < 1:
            raise ValueError(f"auto_switch must be an integer >= 1, got {self.auto_switch!r}")
        for name, least in _RELAX_COUNTS:
            v = getattr(self, name)
            if not _is_int(v) or v < least:
                raise ValueError(f"{name} must be an integer >= {least}, got {v!r}")
            object.__setattr__(self, name, int(v))
        if not isinstance(self.descent_line_search, bool):
            raise ValueError(
                f"descent_line_search must be True or False, got {self.descent_line_search!r}"
            )
        check_positive("armijo_ftol", self.armijo_ftol, strict=False)
        object.__setattr__(self, "armijo_ftol", float(self.armijo_ftol))
        check_positive("stiffness_ridge", self.stiffness_ridge)
        object.__setattr__(self, "stiffness_ridge", float(self.stiffness_ridge))
        check_positive("contact_window", self.contact_window, strict=False)
        object.__setattr__(self, "contact_window", float(self.contact_window))

    @property
    def iteration_cap(self) -> int:
        """``maxiter``, or :data:`DEFAULT_MAXITER` when it is ``None``."""
        return DEFAULT_MAXITER if self.maxiter is None else self.maxiter

    def replace(self, **changes) -> RelaxOptions:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """The options that define a run (the keyword options of :func:`jaxcrack.simulate`).

    stop_depth: stop once ``X_max >= stop_depth`` (a fraction of H in ``(0, 1]``).
    stop_dry_fraction: stop once the dry fraction reaches it (``(0, 1]``). max_events: stop
    after this many flips (``>= 1``). p_max: stop when p would exceed it (``> 0``; ``None``:
    ``p_onset + 20 dgamma``). solver, gtol, maxiter: the relaxation, see :class:`RelaxOptions`.
    snapshot_every: keep ``(u, phi, p)`` every this many events (``>= 1``). on_nonconvergence:
    one of :data:`ON_NONCONVERGENCE`. start: one of :data:`STARTS`. p_search: one of
    :data:`P_SEARCHES`, how the next unstable grid pressure is found: ``"step"`` relaxes at
    every grid pressure, ``"bisect"`` at ``k + 1, k + 2, k + 4, ...`` and then bisects
    (:func:`jaxcrack.step.advance`; the same flips where the margins grow with ``p``).

    Values are kept as given (NumPy scalars become Python scalars), so :meth:`to_dict` is what a
    run directory's manifest and fingerprint have always held.
    """

    stop_depth: float | None = None
    stop_dry_fraction: float | None = None
    max_events: int | None = None
    p_max: float | None = None
    solver: str = DEFAULT_SOLVER
    gtol: float = DEFAULT_GTOL
    maxiter: int | None = None
    snapshot_every: int | None = None
    on_nonconvergence: str = "warn"
    start: str = "onset"
    p_search: str = "step"

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _plain(getattr(self, f.name)))
        if self.stop_depth is not None:
            check_range("stop_depth", self.stop_depth, 0.0, 1.0, closed=(False, True))
        if self.stop_dry_fraction is not None:
            check_range("stop_dry_fraction", self.stop_dry_fraction, 0.0, 1.0, closed=(False, True))
        if self.max_events is not None and (not _is_int(self.max_events) or self.max_events < 1):
            raise ValueError(f"max_events must be an integer >= 1, got {self.max_events!r}")
        if self.p_max is not None:
            check_positive("p_max", self.p_max)
        if self.snapshot_every is not None and (
            not _is_int(self.snapshot_every) or self.snapshot_every < 1
        ):
            raise ValueError(f"snapshot_every must be an integer >= 1, got {self.snapshot_every!r}")
        if self.on_nonconvergence not in ON_NONCONVERGENCE:
            raise ValueError(
                "on_nonconvergence must be 'warn', 'raise' or 'stop', got "
                f"{self.on_nonconvergence!r}"
            )
        if self.start not in STARTS:
            raise ValueError(f"start must be 'onset' or 'zero', got {self.start!r}")
        if self.p_search not in P_SEARCHES:
            raise ValueError(f"p_search must be one of {P_SEARCHES}, got {self.p_search!r}")
        RelaxOptions(self.solver, self.gtol, self.maxiter)  # validates these three

    @property
    def relax(self) -> RelaxOptions:
        """The :class:`RelaxOptions` of every relaxation of the run."""
        return RelaxOptions(self.solver, self.gtol, self.maxiter)

    def to_dict(self) -> dict:
        """``{name: value}`` in :data:`RUN_OPTION_NAMES` order (JSON scalars). ``p_search`` is
        left out at its default ``"step"``, so the manifests and fingerprints of runs made
        before it existed are unchanged."""
        return stored_options({name: getattr(self, name) for name in RUN_OPTION_NAMES})

    @classmethod
    def from_dict(cls, d: dict) -> RunOptions:
        """From a dict holding some of the names (the rest take their defaults); other keys
        are ignored."""
        return cls(**{k: d[k] for k in RUN_OPTION_NAMES if k in d})

    def replace(self, **changes) -> RunOptions:
        return dataclasses.replace(self, **changes)


RUN_OPTION_NAMES = tuple(f.name for f in dataclasses.fields(RunOptions))
# The run options that only say where a run stops: the events before the stop do not depend
# on them, so a run directory may be continued with other values (resume_dir(stops=...)).
STOP_OPTION_NAMES = ("stop_depth", "stop_dry_fraction", "max_events", "p_max")


def current_options(manifest: dict) -> dict:
    """A run directory's run options as they stand: those it was started with (its
    ``options``, which the fingerprint covers) with the stop conditions that a later session
    set (its ``stops``, :data:`STOP_OPTION_NAMES`) in their place."""
    return {**manifest["options"], **manifest.get("stops", {})}


def stop_changes(now: dict, stops, n_done: int) -> dict:
    """The stop conditions of ``stops`` (``{name: value}``, names from
    :data:`STOP_OPTION_NAMES`) that differ from the run options ``now`` of a run that has
    made ``n_done`` events, validated as a run's options are (``ValueError`` naming the option
    and its valid range; a ``max_events`` at or below ``n_done`` too)."""
    if stops is None:
        return {}
    if not isinstance(stops, dict):
        raise ValueError(f"stops must be a dict {{name: value}}, got {type(stops).__name__}")
    bad = sorted(set(stops) - set(STOP_OPTION_NAMES))
    if bad:
        raise ValueError(
            f"unknown stop condition(s) {bad}; valid: {', '.join(STOP_OPTION_NAMES)} (the "
            "other run options define the run and cannot change on resume)"
        )
    new = RunOptions.from_dict({**now, **stops}).to_dict()
    if stops.get("max_events") is not None and new["max_events"] <= n_done:
        raise ValueError(
            f"max_events must exceed the {n_done} events already run, got {stops['max_events']!r}"
        )
    return {k: new.get(k) for k in stops if new.get(k) != now.get(k)}


# Run options added after run directories and sweeps existed: at these defaults they are left
# out of manifests, fingerprints and sweep point hashes, which so stay what they were.
OMITTED_AT_DEFAULT = {"p_search": "step"}


def stored_options(d: dict) -> dict:
    """``d`` without the options of :data:`OMITTED_AT_DEFAULT` that hold their default."""
    return {k: v for k, v in d.items() if OMITTED_AT_DEFAULT.get(k, object()) != v}


def restored_options(d: dict) -> dict:
    """``d`` with the options of :data:`OMITTED_AT_DEFAULT` it lacks at their defaults (the
    inverse of :func:`stored_options`)."""
    return {**OMITTED_AT_DEFAULT, **d}


def run_options_of(options, run_kwargs) -> RunOptions:
    """The :class:`RunOptions` of a call given either ``options`` or the run keywords."""
    if options is None:
        return RunOptions(**run_kwargs)
    if not isinstance(options, RunOptions):
        raise ValueError(f"options must be a RunOptions, got {type(options).__name__}")
    if run_kwargs:
        raise ValueError(
            f"pass either options or the run keywords, not both (got {sorted(run_kwargs)})"
        )
    return options


def relax_options_of(opts: RunOptions, given) -> RelaxOptions:
    """The :class:`RelaxOptions` of a run: ``given``, checked against the run's solver, gtol
    and maxiter, or the run's own."""
    if given is None:
        return opts.relax
    if not isinstance(given, RelaxOptions):
        raise ValueError(f"relax_options must be a RelaxOptions, got {type(given).__name__}")
    same = (given.solver, given.gtol, given.maxiter) == (opts.solver, opts.gtol, opts.maxiter)
    if not same:
        raise ValueError(
            "relax_options must have the run's solver, gtol and maxiter "
            f"({opts.solver!r}, {opts.gtol!r}, {opts.maxiter!r}), got "
            f"({given.solver!r}, {given.gtol!r}, {given.maxiter!r})"
        )
    return given


# The fields of RelaxOptions that a run does not fix: they change how fast a relaxation gets
# to its minimum, not what is asked of it (solver, gtol and maxiter are run options, in the
# fingerprint). A run directory records them per session, and a resumed run may change them.
RELAX_TUNABLES = tuple(
    f.name for f in dataclasses.fields(RelaxOptions) if f.name not in ("solver", "gtol", "maxiter")
)


def tunables_of(options: RelaxOptions) -> dict:
    """``{name: value}`` of the :data:`RELAX_TUNABLES` of ``options`` that differ from their
    defaults (JSON scalars; ``{}`` at the defaults)."""
    base = RelaxOptions()
    return {
        n: getattr(options, n) for n in RELAX_TUNABLES if getattr(options, n) != getattr(base, n)
    }


def with_tunables(opts: RunOptions, tunables: dict | None) -> RelaxOptions:
    """The :class:`RelaxOptions` of the run ``opts`` with ``tunables`` (``{name: value}``,
    names from :data:`RELAX_TUNABLES`) set; ``ValueError`` names an unknown or invalid one."""
    tunables = dict(tunables or {})
    bad = sorted(set(tunables) - set(RELAX_TUNABLES))
    if bad:
        raise ValueError(
            f"unknown relaxation tunable(s) {bad}; valid: {', '.join(RELAX_TUNABLES)} "
            "(solver, gtol and maxiter are run options)"
        )
    return opts.relax.replace(**{k: _plain(v) for k, v in tunables.items()})


def _assignment(text: str, names, what: str) -> tuple[str, str]:
    """``"name=value"`` (command line; ``-`` in the name read as ``_``) as ``(name, raw
    value)``, the name one of ``names``; ``ValueError`` names them."""
    name, eq, raw = text.partition("=")
    name = name.strip().replace("-", "_")
    if not eq or name not in names:
        raise ValueError(
            f"a {what} is written NAME=VALUE with NAME one of {', '.join(names)}; got {text!r}"
        )
    return name, raw.strip()


def parse_stop(text: str) -> tuple[str, object]:
    """``"name=value"`` (``jaxcrack resume --stop``) as ``(name, value)`` for a name of
    :data:`STOP_OPTION_NAMES`: an integer for ``max_events``, a float otherwise, ``None`` for
    ``none``; the range is checked where the stops are applied (:func:`stop_changes`)."""
    name, raw = _assignment(text, STOP_OPTION_NAMES, "stop condition")
    if raw.lower() == "none":
        return name, None
    try:
        return name, int(raw) if name == "max_events" else float(raw)
    except ValueError:
        kind = "an integer" if name == "max_events" else "a number"
        raise ValueError(f"{name} needs {kind} or 'none', got {raw!r}") from None


def parse_tunable(text: str) -> tuple[str, object]:
    """``"name=value"`` (command line) as ``(name, value)``: an integer, a float, or
    ``true`` / ``false``, by the type of the field's default. ``ValueError`` names the problem."""
    name, raw = _assignment(text, RELAX_TUNABLES, "tunable")
    default = getattr(RelaxOptions(), name)
    try:
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false"):
                raise ValueError
            return name, raw.lower() == "true"
        if isinstance(default, int):
            return name, int(raw)
        if isinstance(default, float):
            return name, float(raw)
        return name, raw
    except ValueError:
        kind = type(default).__name__
        raise ValueError(f"tunable {name} needs a value of type {kind}, got {raw!r}") from None


def parse_tunables(texts) -> dict:
    """``["name=value", ...]`` (a repeated command-line option; ``None`` for none) as
    ``{name: value}`` by :func:`parse_tunable`, the last of a repeated name winning."""
    return dict(parse_tunable(t) for t in texts or [])


# The Args section of the docstrings of simulate and simulate_batch (jaxcrack.invasion).
RUN_ARGS_DOC = """
    Args:
      lattice: :class:`TriangularLattice`.
      gamma: drying resistances, see :func:`~jaxcrack.random_gamma`.
      params: concrete :class:`Params`.
      stop_depth: stop once ``X_max >= stop_depth`` (a fraction of H in ``(0, 1]``).
      stop_dry_fraction: stop once the dry fraction reaches this value.
      max_events: stop after this many flips.
      p_max: stop when p would exceed it. Default ``p_onset + 20 dgamma``, past which even a
        rigid lattice has dried every reachable cell.
      solver, gtol, maxiter: relaxation options, see :func:`~jaxcrack.relax`.
      snapshot_every: keep ``(u, phi, p)`` every this many events (the final state is always
        kept).
      on_nonconvergence: ``"warn"`` (default; recorded on the event and warned), ``"raise"``
        (:class:`NonConvergenceError`) or ``"stop"`` (end the run, stop_reason
        ``"nonconverged"``).
      progress: show a tqdm bar (default: when stderr is a terminal).
      start: ``"onset"`` (default) starts one grid step below the analytic onset of
        eq. (air invasion condition) from the exact uniaxial state; ``"zero"`` steps from
        ``p = 0``. Both give the same run.
      initial_phi: ``(M,)`` 0/1 mask of cells dry from the start, e.g. an initial crack
        (:func:`~jaxcrack.initial_crack`; paper, Sec. V C). Needs ``start="zero"``
        and an explicit ``p_max``; the hardness condition is then not enforced, since a dry
        region can grow where the first invasion cannot happen. Default: all wet.
      p_start: with ``initial_phi`` only: relax the undeformed lattice at this pressure
        (rounded down to the grid ``n dp``, as ``p_max`` is) and go on from there; default 0.
        With ``p_max`` equal to it the run stays at one pressure: it ends once no interface
        cell is unstable there.
      p_search: ``"step"`` (default) relaxes at every grid pressure on the way to the next
        event; ``"bisect"`` tries ``k + 1, k + 2, k + 4, ...`` grid steps and bisects, so a gap
        of ``n`` grid steps costs about ``2 log2 n`` relaxations. It finds the same first
        unstable grid pressure where the margins grow with ``p`` at fixed phi (tested against
        stepping), and pays where events are many grid steps apart (a fine ``dp``).
"""
