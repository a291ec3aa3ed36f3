"""Inverse calibration: which ``K`` and ``G`` (and ``dgamma``) explain an observed run?

The data are an :class:`~jaxcrack.observation.Observation`: gamma, the flipped cells and
their grid pressures. The parameters are ``theta = (log K, log G)``, optionally with
``log dgamma`` when the normalised disorder ``xi = (gamma - 1)/dgamma`` is known and only its
amplitude is not. docs/calibration.md describes the method and measures it.

**Model of one event (teacher forcing).** The observed masks are imposed: for each trial
``theta`` the run is replayed flip by flip -- after flip ``k-1`` the lattice is relaxed at its
pressure ``p_{k-1}`` (warm started from the state before, as the run itself does), the
pressure is raised to ``p_k`` along the relaxed branch (scaled warm start, relax) and cell
``k`` is flipped. The prediction for a *leading* event ``k`` (the first flip at a new grid
pressure, :func:`~jaxcrack.observation.leading_events`) is the continuous pressure
``p*_k(theta)`` at which the relaxed branch from the state after flip ``k-1`` first makes an
interface cell unstable (:func:`jaxcrack.sensitivity.next_event_pressure`); for event 0 of an
all-wet start it is the closed-form onset ``p (1 + U_a(p)) = min gamma_top`` (eqs. air
invasion condition, Ua), which depends on ``K + G`` only. Each prediction is a smooth function
of ``theta`` with an exact derivative from the implicit function theorem (``jax.jacfwd``
through the package's implicit derivatives, never finite differences).

**Quantisation.** An observed leading pressure ``p_k`` says only that the crossing lies in
``(p_k - dp, p_k]``: the residual is ``r_k = (p*_k - (p_k - dp/2)) / sigma`` with the standard
deviation of a uniform error, ``sigma = dp / sqrt(12)``; an exact model gives
``chi2 / dof ~ 1`` and ``|p*_k - p_k + dp/2| <= dp/2``.

**Avalanche events** (a flip at the pressure of the flip before it) say only that the cell
was unstable there. They are *left out of the misfit* -- as inequalities they would be
active only where the model is already wrong by a whole flip -- and used as a check instead:
the replay at the estimate reports how many of them the model reproduces (the observed cell
unstable at its pressure) and how many leading events have the observed cell as the
predicted critical one.

**Fit.** Levenberg-Marquardt (Marquardt's diagonal scaling) on the exact Jacobian, on the
host: every evaluation replays the run with warm starts, so the residual is not one traced
function of ``theta`` that a library solver could own. It stops when the step is below
``xtol`` standard errors. The covariance is ``(J^T J)^{-1}``, scaled by ``chi2/dof`` when that
exceeds 1 (a model error the quantisation does not explain).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from . import analytic
from ._checks import check_positive, check_range, require_x64
from .observation import Observation
from .options import DEFAULT_SOLVER, SOLVERS, RelaxOptions
from .sensitivity import SENSITIVITY_GTOL
from .teacher_forcing import ReplayModel

__all__ = [
    "Calibration",
    "fit",
    "residuals",
    "misfit_profile",
    "fit_dir",
    "PARAM_NAMES",
    "CALIBRATION_FILE",
]

PARAM_NAMES = ("log_K", "log_G", "log_dgamma")
CALIBRATION_FILE = "calibration.json"


@dataclasses.dataclass
class Calibration:
    """The result of :func:`fit`.

    names: the fitted parameters (``log_K``, ``log_G`` [, ``log_dgamma``]); theta, theta0:
    ``(P,)`` estimate and start; cov: ``(P, P)`` covariance of theta; stderr: ``(P,)``;
    K, G, dgamma: the estimate (dgamma the fitted or the observed one); events: ``(L,)`` the
    leading events used, kinds: their kind (onset, drying, rewetting); p_obs, p_pred: their
    observed grid pressure and predicted crossing; residuals: ``(p_pred - (p_obs - dp/2))/
    sigma`` with ``sigma = dp/sqrt(12)``; chi2, dof, cov_scale: the misfit, ``L - P`` and the
    factor ``max(1, chi2/dof)`` applied to cov; converged, message, iterations: the
    Levenberg-Marquardt record (one dict per iteration); checks: the consistency counts at the
    estimate (avalanche flips reproduced, predicted critical cells, relaxations converged);
    n_events: events of the observation replayed; evaluations, wall_s: cost; relax_options:
    the relaxations' solver and tolerance (:func:`misfit_profile` uses the same).
    """

    names: tuple
    theta: np.ndarray
    theta0: np.ndarray
    cov: np.ndarray
    stderr: np.ndarray
    K: float
    G: float
    dgamma: float | None
    events: np.ndarray
    kinds: list
    p_obs: np.ndarray
    p_pred: np.ndarray
    residuals: np.ndarray
    dp: float
    chi2: float
    dof: int
    cov_scale: float
    converged: bool
    message: str
    iterations: list
    checks: dict
    n_events: int
    evaluations: int
    wall_s: float
    relax_options: RelaxOptions = RelaxOptions()

    @property
    def correlation(self) -> np.ndarray:
        """``(P, P)`` correlation matrix of the estimates."""
        s = np.sqrt(np.diag(self.cov))
        return self.cov / np.outer(s, s)

    def identifiability(self) -> dict:
        """What the data determine: the relative standard errors of ``K + G`` (fixed by the
        onset alone, eq. Ua) and of ``K - G``, the correlation of ``log K`` and ``log G`` and the
        principal axes of their covariance (standard errors along each, in log units)."""
        C = self.cov[:2, :2]
        K, G = self.K, self.G
        w_sum = np.array([K, G]) / (K + G)
        w_diff = np.array([K, -G]) / (K - G) if K != G else np.array([np.inf, np.inf])
        evals, evecs = np.linalg.eigh(C)
        return {
            "corr_logK_logG": float(self.correlation[0, 1]),
            "rel_se_K_plus_G": float(np.sqrt(w_sum @ C @ w_sum)),
            "rel_se_K_minus_G": float(np.sqrt(w_diff @ C @ w_diff)),
            "principal_se": [float(np.sqrt(max(e, 0.0))) for e in evals],
            "principal_axes": [[float(v) for v in evecs[:, i]] for i in range(2)],
        }

    def summary(self, title: str = "calibration") -> str:
        """The estimate with its standard errors, the identifiability and the checks, as text."""
        ident = self.identifiability()
        names = ("K", "G", "dgamma")[: len(self.names)]
        rows = [
            f"{n:>10} = {v:.8g} +- {s:.3g}   ({name} = {math.exp(v):.8g} with a relative "
            f"standard error of {s:.2g})"
            for n, v, s, name in zip(self.names, self.theta, self.stderr, names, strict=True)
        ]
        k = {kind: self.kinds.count(kind) for kind in ("onset", "drying", "rewetting")}
        checks = ", ".join(f"{key.replace('_', ' ')} {v}" for key, v in self.checks.items())
        return "\n".join(
            [f"{title}: {self.message}"]
            + rows
            + [
                f"correlation(log K, log G) = {ident['corr_logK_logG']:.3f}; relative standard "
                f"error of "
                f"K + G {ident['rel_se_K_plus_G']:.3g}, of K - G {ident['rel_se_K_minus_G']:.3g}",
                f"chi2 = {self.chi2:.4g} for {self.dof} dof (covariance scaled by "
                f"{self.cov_scale:.3g}); {len(self.events)} leading events ({k['onset']} onset, "
                f"{k['drying']} drying, {k['rewetting']} rewetting) of {self.n_events} flips",
                f"checks at the estimate: {checks}",
            ]
        )

    def to_dict(self) -> dict:
        """Everything as JSON-ready Python values."""
        return {
            "names": list(self.names),
            "estimate": {"K": self.K, "G": self.G, "dgamma": self.dgamma},
            "theta": self.theta.tolist(),
            "theta0": self.theta0.tolist(),
            "stderr": self.stderr.tolist(),
            "cov": self.cov.tolist(),
            "correlation": self.correlation.tolist(),
            "identifiability": self.identifiability(),
            "chi2": self.chi2,
            "dof": self.dof,
            "cov_scale": self.cov_scale,
            "converged": self.converged,
            "message": self.message,
            "dp": self.dp,
            "n_events": self.n_events,
            "n_leading": int(self.events.shape[0]),
            "kinds": {k: self.kinds.count(k) for k in ("onset", "drying", "rewetting")},
            "checks": self.checks,
            "events": self.events.tolist(),
            "p_obs": self.p_obs.tolist(),
            "p_pred": self.p_pred.tolist(),
            "residuals": self.residuals.tolist(),
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "wall_s": self.wall_s,
            "solver": self.relax_options.solver,
            "gtol": self.relax_options.gtol,
        }


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------


def _check_start(obs, K0, G0, fit_dgamma, dgamma0) -> float:
    """Validate the start; returns the smallest surface gamma of the start's gamma field."""
    check_positive("K0", K0)
    check_positive("G0", G0)
    if fit_dgamma:
        if obs.dgamma is None:
            raise ValueError(
                "fit_dgamma needs the observation's dgamma (to know the normalised disorder "
                "xi = (gamma - 1)/dgamma); give dgamma in observation.json"
            )
        if dgamma0 is None:
            raise ValueError("fit_dgamma needs a start dgamma0 in (0, 1)")
        check_range("dgamma0", dgamma0, 0.0, 1.0)
        gamma0 = 1.0 + dgamma0 * obs.xi
    else:
        gamma0 = obs.gamma
    gmin = analytic.surface_gamma_min(obs.lattice, gamma0)
    if not analytic.air_invades(K0, G0, gmin, obs.nu):
        drive = float(analytic.max_invasion_drive(K0, G0, obs.nu))
        raise ValueError(
            f"start K0 = {K0:g}, G0 = {G0:g} is outside the valid range: K0 + G0 is below the "
            f"hardness condition (eq. hardness condition), p (1 + U_a(p)) never exceeds "
            f"{drive:.6g} < min surface gamma {gmin:.6g}, so air never invades"
        )
    return gmin


def fit(
    obs: Observation,
    K0: float,
    G0: float,
    *,
    fit_dgamma: bool = False,
    dgamma0: float | None = None,
    n_events: int | None = None,
    solver: str = DEFAULT_SOLVER,
    gtol: float = SENSITIVITY_GTOL,
    maxiter: int | None = None,
    max_iter: int = 30,
    xtol: float = 1e-3,
    chunk: int = 8,
    onset_start: bool = True,
    continuation: bool = True,
    progress: bool = False,
) -> Calibration:
    """Fit ``theta = (log K, log G[, log dgamma])`` to ``obs`` by Levenberg-Marquardt.

    Args:
      obs: the observed run (:mod:`jaxcrack.observation`).
      K0, G0: the start (> 0, with air invasion possible: eq. hardness condition).
      fit_dgamma: also fit dgamma (needs ``obs.dgamma``, which fixes ``xi``); start ``dgamma0``.
      n_events: use only the first ``n_events`` flips.
      solver, gtol, maxiter: the relaxations of the replay and of the predictions (gtol
        defaults to the tight :data:`~jaxcrack.sensitivity.SENSITIVITY_GTOL`: an implicit
        derivative is as good as the equilibrium it linearises).
      max_iter: Levenberg-Marquardt iterations; xtol: stop when every component of the step
        is below ``xtol`` standard errors.
      chunk: leading events per vmapped batch of predictions.
      onset_start: for an all-wet start, first move ``(K0, G0)`` along its ray (``K0 : G0``
        kept) onto the observed onset: ``K + G`` from eq. (Ua) in closed form at the middle of
        the onset's quantisation interval. Far from it most replayed events are already unstable
        at the pressure before them, and such predictions have no derivative.
      continuation: fit the first ``P + 1`` leading events, then twice as many from that
        estimate, and so on up to all of them: each stage starts close to its minimum, where
        no replayed event is far from its observed pressure (from a start a factor 3 off in
        ``K/G``, the fit to all events at once ends in a local minimum of a crack-like run).
      progress: a tqdm bar over the iterations.
    Returns:
      :class:`Calibration`. Raises ``ValueError`` for a bad start, too few leading events or a
      start at which some leading event has no instability on its branch.
    """
    require_x64()
    if not isinstance(obs, Observation):
        raise ValueError(f"obs must be an Observation, got {type(obs).__name__}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    ropts = RelaxOptions(solver, gtol, maxiter)
    if n_events is not None:
        obs = obs.head(n_events)
    for name, v, lo in (("max_iter", max_iter, 1), ("chunk", chunk, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(xtol, float) and 0 < xtol < 1):
        raise ValueError(f"xtol must be a float in (0, 1), got {xtol!r}")
    gmin = _check_start(obs, K0, G0, fit_dgamma, dgamma0)
    P = 3 if fit_dgamma else 2
    prob = ReplayModel(obs, fit_dgamma, ropts, chunk)
    L = prob.events.shape[0]
    if L < P + 1:
        raise ValueError(
            f"the observation has {L} informative (leading) event(s) in {obs.n_events} flips; "
            f"fitting {P} parameters needs at least {P + 1}. Flips inside an avalanche (at the "
            "pressure of the flip before) carry no pressure information; observe further."
        )
    t0 = time.perf_counter()
    theta0 = np.log([K0, G0] + ([dgamma0] if fit_dgamma else []))
    theta = theta0.copy()
    if onset_start and prob.events[0] == 0:
        theta[:2] += math.log(_onset_sum(obs, gmin) / (K0 + G0))
    stages = _stages(prob.events, P) if continuation else [prob.events.shape[0]]
    record, bar = [], _bar(progress, max_iter * len(stages))
    try:
        for n_lead in stages:
            sub = (
                prob
                if n_lead == stages[-1]
                else ReplayModel(
                    obs.head(int(prob.events[n_lead - 1]) + 1), fit_dgamma, ropts, chunk
                )
            )
            ev = sub.evaluate(theta)
            if not ev.valid:
                at = (
                    f"start K0 = {K0:g}, G0 = {G0:g} is outside the valid range"
                    if n_lead == stages[0]
                    else f"the estimate from fewer leading events (K = {math.exp(theta[0]):g}, "
                    f"G = {math.exp(theta[1]):g}) fails on the first {n_lead}"
                )
                raise ValueError(f"{at}: {ev.problem}")
            ev, converged, message = _levenberg_marquardt(sub, ev, max_iter, xtol, record, bar)
            theta = ev.theta
            prob.evaluations += sub.evaluations if sub is not prob else 0
    finally:
        bar.close()
    return _result(prob, ev, theta0, converged, message, record, time.perf_counter() - t0)


def residuals(
    obs: Observation,
    theta,
    *,
    fit_dgamma: bool = False,
    solver: str = DEFAULT_SOLVER,
    gtol: float = SENSITIVITY_GTOL,
    maxiter: int | None = None,
    chunk: int = 8,
) -> dict:
    """The misfit at ``theta = (log K, log G[, log dgamma])``: the observation replayed, the
    leading events predicted.

    Returns ``{"events": (L,), "p_pred": (L,), "r": (L,), "J": (L, P), "checks": dict}`` with
    ``r = (p_pred - (p_obs - dp/2)) / (dp/sqrt(12))`` and ``J = dr/dtheta`` from the implicit
    derivatives.
    """
    require_x64()
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != ((3,) if fit_dgamma else (2,)) or not np.all(np.isfinite(theta)):
        raise ValueError(f"theta must be {3 if fit_dgamma else 2} finite numbers, got {theta}")
    prob = ReplayModel(obs, fit_dgamma, RelaxOptions(solver, gtol, maxiter), chunk)
    e = prob.evaluate(theta)
    return {"events": prob.events, "p_pred": e.p_pred, "r": e.r, "J": e.J, "checks": e.checks}


def _stages(events, P) -> list[int]:
    """Leading events per continuation stage: ``P + 1``, doubling, then all of them."""
    L = int(events.shape[0])
    out, n = [], P + 1
    while n < L:
        out.append(n)
        n *= 2
    return out + [L]


def _levenberg_marquardt(prob, ev, max_iter, xtol, record, bar):
    """Marquardt-scaled damped Gauss-Newton from the evaluation ``ev``; appends one dict per
    iteration to ``record``. Returns ``(best evaluation, converged, message)``."""
    lam, L = 1e-3, int(prob.events.shape[0])
    for it in range(1, max_iter + 1):
        A, g = ev.J.T @ ev.J, ev.J.T @ ev.r
        d = np.where(np.diag(A) > 0, np.diag(A), 1.0)
        se = np.sqrt(np.diag(_pinv(A)))
        step = np.linalg.solve(A + lam * np.diag(d), -g)
        small = bool(np.all(np.abs(step) <= xtol * se))
        trial = prob.evaluate(ev.theta + step)
        chi2, chi2_t = float(ev.r @ ev.r), float(trial.r @ trial.r)
        accept = trial.valid and chi2_t < chi2
        record.append(
            {
                "leading_events": L,
                "iteration": it,
                "theta": (ev.theta + step).tolist(),
                "chi2": chi2_t if trial.valid else None,
                "lambda": lam,
                "accepted": accept,
                "step_in_se": (np.abs(step) / se).tolist(),
            }
        )
        bar.update(1)
        bar.set_postfix(events=L, chi2=f"{min(chi2, chi2_t):.4g}", lam=f"{lam:.1e}")
        if accept:
            ev, lam = trial, max(lam / 5.0, 1e-12)
        else:
            lam *= 5.0
        if small:
            return ev, True, f"step below {xtol:g} standard errors"
        if lam > 1e12:
            return ev, False, "no decrease of chi2 at any damping"
    return ev, False, "max_iter reached"


def _onset_sum(obs, gmin) -> float:
    """``K + G`` whose onset ``p (1 + U_a(p)) = gmin`` (the smallest surface gamma; eqs. air
    invasion condition, Ua) lies at the middle of event 0's quantisation interval:
    ``U_a = gmin/p - 1``."""
    p = float(obs.p[0]) - 0.5 * obs.dp
    strain = 1.0 - gmin / p
    if not 0.0 < strain < obs.nu / (obs.nu + 1.0):
        raise ValueError(
            f"the first event's pressure {obs.p[0]:.9g} is not an onset of this gamma field "
            f"(min surface gamma {gmin:.9g}): no K + G puts p (1 + U_a(p)) = gamma_min there"
        )
    return 2.0 * p / ((obs.nu + 1.0) * strain**obs.nu)


def _pinv(A):
    return np.linalg.pinv(A, rcond=1e-14, hermitian=True)


def _bar(progress, total):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="calibrate", unit="it", disable=not progress, leave=False)


def _result(prob, ev, theta0, converged, message, record, wall):
    L, P = ev.J.shape
    dof = L - P
    chi2 = float(ev.r @ ev.r)
    scale = max(1.0, chi2 / dof) if dof > 0 else 1.0
    cov = _pinv(ev.J.T @ ev.J) * scale
    th = ev.theta
    obs = prob.obs
    return Calibration(
        names=PARAM_NAMES[:P],
        theta=th,
        theta0=np.asarray(theta0, float),
        cov=cov,
        stderr=np.sqrt(np.diag(cov)),
        K=float(np.exp(th[0])),
        G=float(np.exp(th[1])),
        dgamma=float(np.exp(th[2])) if P == 3 else obs.dgamma,
        events=prob.events,
        kinds=prob.kinds,
        p_obs=prob.p_obs,
        p_pred=ev.p_pred,
        residuals=ev.r,
        dp=obs.dp,
        chi2=chi2,
        dof=dof,
        cov_scale=scale,
        converged=converged,
        message=message,
        iterations=record,
        checks=ev.checks,
        n_events=obs.n_events,
        evaluations=prob.evaluations,
        wall_s=wall,
        relax_options=prob.st.ropts,
    )


def misfit_profile(
    obs: Observation, cal: Calibration, *, n: int = 7, span: float = 3.0, progress=False
) -> dict:
    """``chi2`` on an ``n x n`` grid in ``(log K, log G)`` of ``span`` standard errors either
    side of the estimate (a fitted ``log dgamma`` held at its estimate), for the contour
    figure and to check the quadratic model of the covariance.

    Returns ``{"log_K": (n,), "log_G": (n,), "chi2": (n, n) [i: log_K, j: log_G]}``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    check_positive("span", span)
    obs = obs.head(cal.n_events)
    prob = ReplayModel(obs, len(cal.names) == 3, cal.relax_options, 8)
    a = cal.theta[0] + span * cal.stderr[0] * np.linspace(-1, 1, n)
    b = cal.theta[1] + span * cal.stderr[1] * np.linspace(-1, 1, n)
    chi2 = np.full((n, n), np.nan)
    bar = _bar(progress, n * n)
    try:
        for i in range(n):
            for j in range(n):
                th = cal.theta.copy()
                th[0], th[1] = a[i], b[j]
                e = prob.evaluate(th)
                chi2[i, j] = float(e.r @ e.r) if e.valid else np.nan
                bar.update(1)
    finally:
        bar.close()
    return {"log_K": a, "log_G": b, "chi2": chi2, "span": span}


def fit_dir(
    path,
    K0: float,
    G0: float,
    *,
    out=None,
    profile_n: int = 7,
    figure: bool = True,
    formats=("png", "pdf"),
    **fit_kwargs,
) -> tuple[Calibration, dict | None, list[Path]]:
    """Calibrate the run in directory ``path`` (:func:`jaxcrack.observation.load`) and write
    ``calibration.json`` (the :meth:`Calibration.to_dict` record plus the misfit profile) and
    the figure ``calibration.png``/``.pdf`` into ``out`` (default ``path``).

    Returns ``(calibration, profile or None, written files)``; ``profile_n = 0`` skips the
    profile.
    """
    from .files import atomic_write, json_bytes
    from .observation import load

    obs = load(path)
    out = Path(path if out is None else out)
    cal = fit(obs, K0, G0, **fit_kwargs)
    prof = None
    if profile_n:
        prof = misfit_profile(obs, cal, n=profile_n, progress=fit_kwargs.get("progress", False))
    record = cal.to_dict()
    record["source"] = str(path)
    if prof is not None:
        record["profile"] = {k: np.asarray(v).tolist() for k, v in prof.items()}
    out.mkdir(parents=True, exist_ok=True)
    f = out / CALIBRATION_FILE
    atomic_write(f, json_bytes(_finite(record)))
    written = [f]
    if figure:
        from .plot import plot_calibration, save_figure

        written += save_figure(plot_calibration(cal, prof), out / "calibration", formats)
    return cal, prof, written


def _finite(obj):
    """JSON has no nan/inf: write them as null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj
