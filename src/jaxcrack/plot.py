"""Figures in the style of the paper (S. Kitsunezaki, PRE 87, 052805 (2013)).

- :func:`plot_snapshot`: a deformed-lattice snapshot as in Figs. 3 and 4 (gray scale of the
  volumetric strain, dry cells outlined in bold, ``(p-1)/dgamma`` in a corner).
- :func:`plot_drying_curves`: dry fraction and ``X_max`` against ``(p-1)/dgamma`` (Fig. 2).
- :func:`plot_delta_x`: ``Delta X`` against ``X_0`` on log-log axes with the fitted ``alpha'``
  (Figs. 6 and 7).
- :func:`plot_snapshot_series`: up to ``n`` snapshots of a run side by side.
- :func:`save_snapshot_frames`, :func:`save_snapshot_movie`: every snapshot of a run as a
  numbered PNG frame sequence, and as an animated GIF (Pillow, which matplotlib already needs).
- :func:`save_run_figures`: all of the above for one result (``jaxcrack plot`` and ``demo``).
- :func:`plot_calibration`: the misfit contours of a calibration with the estimate and its
  error ellipses, and the residuals of the leading events (:mod:`jaxcrack.calibrate`).
- :func:`save_figure`: write a figure as PNG and PDF.

Only the object-oriented matplotlib API is used (:class:`matplotlib.figure.Figure`); importing this
module does not import ``pyplot`` or select a backend, so it is safe on headless machines. Each
plot function draws into ``ax`` when given and otherwise makes a new ``Figure``; it returns the
figure it drew into.

Plot coordinates: the horizontal axis is ``y`` (periodic direction), the vertical axis is the
depth ``x`` pointing *down*, so the free top surface (row 0) is at the top of the picture.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .drawing import cell_polygons, drawn_displacement, volumetric_strain_np

__all__ = [
    "cell_polygons",
    "drawn_displacement",
    "volumetric_strain_np",
    "plot_snapshot",
    "plot_drying_curves",
    "plot_delta_x",
    "plot_snapshot_series",
    "save_snapshot_frames",
    "save_snapshot_movie",
    "save_run_figures",
    "onset_reduced_pressure",
    "plot_calibration",
    "save_figure",
    "new_axes",
    "first_per_x0",
]

# Above this many cells the filled triangles are rasterised in vector output (PDF size).
_RASTER_CELLS = 5000


def new_axes(figsize):
    """A new :class:`~matplotlib.figure.Figure` (constrained layout, no pyplot) and its axes."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def _tex_num(v) -> str:
    """``v`` for mathtext: ``10^{4}``, ``2\\times10^{4}``, or plain decimals for moderate values."""
    v = float(v)
    if v == 0 or 1e-3 <= abs(v) < 1e3:
        return f"{v:.3g}"
    mant, ex = f"{v:.2e}".split("e")
    mant = mant.rstrip("0").rstrip(".")
    ex = int(ex)
    return f"10^{{{ex}}}" if mant == "1" else f"{mant}\\times10^{{{ex}}}"


def _param_text(params) -> str:
    return (
        rf"$\tilde K = {_tex_num(params.K)}$, $\tilde G = {_tex_num(params.G)}$, "
        rf"$\Delta\gamma = {_tex_num(params.dgamma)}$"
    )


def _reduced_pressure(p, dgamma):
    return (np.asarray(p, dtype=np.float64) - 1.0) / float(dgamma)


def plot_snapshot(
    lattice,
    u,
    phi,
    p,
    params,
    *,
    scale: float = 5.0,
    ax=None,
    dU=None,
    colorbar: bool = True,
    edges: bool | None = None,
    label: str | None = None,
    floating: str = "smoothed",
):
    """Snapshot of the deformed lattice in the style of the paper's Figs. 3 and 4.

    Vertices are drawn at ``positions + scale * u``. With ``floating="smoothed"`` (default) the
    vertices whose displacement the energy leaves free (not held by wet cells attached to the
    fixed bottom) are drawn at the harmonic extension of the others (:func:`drawn_displacement`);
    ``"computed"`` draws the solver's ``u`` everywhere. Each cell is filled with its volumetric
    strain ``tr U`` on a gray scale over ``[U_i - dU, U_i + dU]`` (black = most compressed,
    values outside are clipped), where ``U_i`` is the isotropic strain of eq. (Ui) at ``p`` and
    ``dU = 1/(6 sqrt(10 K))`` as in the caption of Fig. 3. Dry cells are outlined in bold;
    ``(p-1)/dgamma`` is written in the lower-left corner. The top surface is at the top.

    Args:
      lattice: :class:`~jaxcrack.TriangularLattice`.
      u: ``(N, 2)`` displacements (scaled units).
      phi: ``(M,)`` dry mask (1/True dry).
      p: scaled pressure ``p~`` of the state.
      params: :class:`~jaxcrack.Params` (``K``, ``nu``, ``dgamma`` used).
      scale: magnification of the displacements (paper: 5).
      ax: matplotlib axes to draw into; a new figure when ``None``.
      dU: half-width of the gray scale; default ``1/(6 sqrt(10 K))``.
      colorbar: add a labelled colorbar.
      edges: draw thin cell edges; default when the lattice has at most 6400 cells.
      label: corner text; default ``(p-1)/dgamma`` formatted with two decimals.
      floating: ``"smoothed"`` or ``"computed"``, how to draw the vertices that the energy
        leaves free. The gray scale always shows the computed ``tr U``.

    Returns:
      The matplotlib figure drawn into.
    """
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import Normalize

    from . import analytic

    if floating not in ("smoothed", "computed"):
        raise ValueError(f"floating must be 'smoothed' or 'computed', got {floating!r}")
    smooth = floating == "smoothed"
    phi = np.asarray(phi)
    if phi.shape != (lattice.num_cells,):
        raise ValueError(f"phi must have shape (M,) = ({lattice.num_cells},), got {phi.shape}")
    dry = phi > 0.5
    K = float(params.K)
    nu = float(params.nu)
    p = float(p)
    if dU is None:
        dU = 1.0 / (6.0 * math.sqrt(10.0 * K))
    Ui = float(analytic.U_i(p, K, nu))
    tr = volumetric_strain_np(lattice, u)
    polys = cell_polygons(lattice, drawn_displacement(lattice, u, phi) if smooth else u, scale)

    if ax is None:
        aspect = (lattice.H + 1.0) / (lattice.ny + 0.5)
        fig, ax = new_axes((6.4, max(2.5, 5.4 * aspect) + 0.4))
    else:
        fig = ax.figure
    if edges is None:
        edges = lattice.num_cells <= 6400
    many = lattice.num_cells > _RASTER_CELLS
    norm = Normalize(vmin=Ui - dU, vmax=Ui + dU, clip=False)
    fill = PolyCollection(
        polys,
        array=tr,
        cmap="gray",
        norm=norm,
        # Without edges, a thin face-coloured edge hides the antialiasing seams.
        edgecolors=(0.35, 0.35, 0.35) if edges else "face",
        linewidths=0.15 if edges else 0.3,
        rasterized=many,
    )
    ax.add_collection(fill)
    if np.any(dry):
        ax.add_collection(
            PolyCollection(
                polys[dry],
                facecolors="none",
                edgecolors="tab:red",
                linewidths=1.4 if lattice.num_cells <= 6400 else 0.8,
                joinstyle="round",
            )
        )
    lo = polys.reshape(-1, 2).min(axis=0)
    hi = polys.reshape(-1, 2).max(axis=0)
    pad = 0.3
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(hi[1] + pad, lo[1] - pad)  # depth increases downward
    ax.set_aspect("equal")
    ax.set_xlabel(r"$y$ (cell edges)")
    ax.set_ylabel(r"depth $x$ (cell edges)")
    if label is None:
        label = f"{_reduced_pressure(p, params.dgamma):.2f}"
    ax.text(
        0.015,
        0.015,
        label,
        transform=ax.transAxes,
        ha="left",
        va="bottom",
        fontsize=11,
        bbox=dict(boxstyle="round,pad=0.2", facecolor="white", edgecolor="0.5", alpha=0.85),
    )
    if colorbar:
        cb = fig.colorbar(fill, ax=ax, extend="both", shrink=0.9, pad=0.02)
        cb.set_label(r"volumetric strain $\tilde u_{\alpha\alpha}$")
        cb.ax.axhline(Ui, color="tab:blue", lw=1.0)
        cb.formatter.set_useOffset(False)
        cb.update_ticks()
    n_dry = int(dry.sum())
    ax.set_title(
        rf"$N_x \times N_y = {lattice.nx} \times {lattice.ny}$, {_param_text(params)}; "
        rf"{n_dry} dry (red), $u \times {scale:g}$",
        fontsize=8,
    )
    return fig


def onset_reduced_pressure(result) -> float:
    """``(p_c - 1)/dgamma`` of the analytic onset pressure ``p_c`` of the run's surface
    (eq. air invasion condition with the smallest surface ``gamma``)."""
    from . import analytic

    prm = result.params
    pc = analytic.surface_onset_pressure(result.lattice, result.gamma, prm.K, prm.G, prm.nu)
    return float(_reduced_pressure(pc, prm.dgamma))


def plot_drying_curves(result, ax=None, *, mark_onset: bool = True):
    """Dry fraction and ``X_max`` against ``(p-1)/dgamma`` (the graph of the paper's Fig. 2).

    Both are dimensionless in ``[0, 1]`` and share the vertical axis. Each event is one point
    (after the flip), so the many flips at one pressure appear as vertical runs.

    Args:
      result: :class:`~jaxcrack.SimulationResult`.
      ax: axes to draw into; a new figure when ``None``.
      mark_onset: draw the analytic onset pressure of the run's surface
        (:func:`onset_reduced_pressure`) as a dashed vertical line.

    Returns:
      The matplotlib figure drawn into.
    """
    if ax is None:
        fig, ax = new_axes((6.0, 4.2))
    else:
        fig = ax.figure
    params = result.params
    x = _reduced_pressure(result.events.p, params.dgamma)
    obs = result.observables
    if x.size:
        style = dict(lw=1.5, marker=".", ms=3 if x.size < 500 else 0, drawstyle="steps-post")
        ax.plot(
            x, np.asarray(obs.dry_fraction), color="k", label=r"dry fraction $\bar\phi$", **style
        )
        ax.plot(x, np.asarray(obs.X_max), color="tab:red", label=r"$X_{max}$", **style)
        ax.legend(loc="best")
    else:
        ax.text(0.5, 0.5, "no events", transform=ax.transAxes, ha="center", va="center")
    if mark_onset:
        x_c = onset_reduced_pressure(result)
        ax.axvline(x_c, color="tab:blue", ls="--", lw=1, label=r"analytic onset $p_c$")
        if x.size:
            ax.legend(loc="best")
    ax.set_xlabel(r"$(\tilde p - 1)/\Delta\gamma$")
    ax.set_ylabel(r"$\bar\phi$,  $X_{max}$")
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    lat = result.lattice
    ax.set_title(
        rf"{_param_text(params)}, $N_x \times N_y = {lat.nx} \times {lat.ny}$ "
        rf"({result.n_events} events, stop: {result.stop_reason.replace('_', ' ')})",
        fontsize=9,
    )
    return fig


def first_per_x0(X0, X1):
    """``{X_0: X_1}`` at the first event reaching each value of ``X_0`` (rounded)."""
    out = {}
    for a, b in zip(np.round(X0, 10), X1, strict=True):
        out.setdefault(float(a), float(b))
    return out


def plot_delta_x(results_or_result, ax=None, x0_max: float = 1.0):
    """``Delta X = sqrt(2 X_1 - X_0^2)`` against ``X_0`` on log-log axes (paper, Fig. 5).

    With several results, ``X_1`` is averaged over runs at equal ``X_0`` (the paper averages
    ``X_1`` over eight runs), using the first event of each run that reaches that ``X_0``; the
    single runs are drawn faintly. ``alpha'`` is fitted by
    :func:`jaxcrack.observables.alpha_prime` on ``0 < X_0 < x0_max`` and shown in the legend
    with its standard error. Moments are the area-weighted ones of
    :mod:`jaxcrack.observables` (``X_0`` is the mean dry depth in cell edges).

    Args:
      results_or_result: a :class:`~jaxcrack.SimulationResult` or a sequence of them.
      ax: axes to draw into; a new figure when ``None``.
      x0_max: upper end of the fit window.

    Returns:
      The matplotlib figure drawn into.
    """
    from .observables import alpha_prime, delta_x

    if isinstance(results_or_result, Sequence):
        results = list(results_or_result)
    else:
        results = [results_or_result]
    if not results:
        raise ValueError("plot_delta_x needs at least one result")
    if ax is None:
        fig, ax = new_axes((5.6, 4.4))
    else:
        fig = ax.figure

    tables = [
        first_per_x0(np.asarray(r.observables.X_0), np.asarray(r.observables.X_1)) for r in results
    ]
    if len(results) > 1:
        for t in tables:
            x0 = np.array(list(t))
            dx = np.asarray(delta_x(x0, np.array(list(t.values()))))
            keep = (x0 > 0) & (dx > 0)
            ax.plot(x0[keep], dx[keep], "-", color="0.75", lw=0.7, zorder=1)
    keys = sorted(set().union(*tables))
    X0 = np.array(keys, dtype=np.float64)
    X1 = np.array([np.mean([t[k] for t in tables if k in t]) for k in keys], dtype=np.float64)
    DX = np.asarray(delta_x(X0, X1), dtype=np.float64)
    show = (X0 > 0) & (DX > 0)
    what = f"mean of {len(results)} runs" if len(results) > 1 else "simulation"
    ax.plot(X0[show], DX[show], "o", ms=3, color="k", label=what, zorder=3)

    try:
        alpha, err = alpha_prime(X0, DX, x0_max=x0_max)
    except ValueError:
        alpha = None
    if alpha is not None:
        ok = np.isfinite(X0) & np.isfinite(DX) & (X0 > 0) & (X0 < x0_max) & (DX > 0)
        lu, lv = np.log(X0[ok]), np.log(DX[ok])
        c = lv.mean() - alpha * lu.mean()
        xs = np.array([X0[ok].min(), X0[ok].max()])
        err_txt = "" if not np.isfinite(err) else rf" \pm {err:.2f}"
        ax.plot(
            xs,
            np.exp(c) * xs**alpha,
            "-",
            color="tab:red",
            lw=2,
            label=rf"fit $X_0 < {x0_max:g}$: $\alpha' = {alpha:.2f}{err_txt}$",
            zorder=4,
        )
    else:
        ax.plot([], [], " ", label=rf"$\alpha'$: too few points with $X_0 < {x0_max:g}$")
    if np.any(show):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.axvline(x0_max, color="0.5", ls=":", lw=1)
    else:
        ax.text(0.5, 0.5, r"no points with $\Delta X > 0$", transform=ax.transAxes, ha="center")
    ax.set_xlabel(r"$X_0$ (mean dry depth, cell edges)")
    ax.set_ylabel(r"$\Delta X = \sqrt{2X_1 - X_0^2}$")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left")
    p0 = results[0].params
    ax.set_title(
        _param_text(p0),
        fontsize=9,
    )
    return fig


def plot_snapshot_series(result, n: int = 4, *, scale: float = 5.0):
    """Up to ``n`` snapshots of ``result`` side by side, evenly picked along the run (the last
    panel is the final state); one shared colorbar. Returns the figure."""
    from matplotlib.figure import Figure

    snaps = result.snapshots
    if not snaps:
        raise ValueError("the result has no snapshots")
    pick = np.unique(np.linspace(0, len(snaps) - 1, min(n, len(snaps))).round().astype(int))
    lat = result.lattice
    k = len(pick)
    aspect = (lat.H + 1.0) / (lat.ny + 0.5)
    fig = Figure(figsize=(3.2 * k + 1.0, 3.2 * aspect + 0.8), layout="constrained")
    axes = fig.subplots(1, k, squeeze=False)[0]
    for j, (ax, i) in enumerate(zip(axes, pick, strict=True)):
        s = snaps[i]
        plot_snapshot(lat, s.u, s.phi, s.p, result.params, ax=ax, scale=scale, colorbar=j == k - 1)
        ax.set_title(f"after event {s.event}", fontsize=9)
        if j:
            ax.set_ylabel("")
    return fig


def _common_limits(result, scale):
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    for s in result.snapshots:
        u = drawn_displacement(result.lattice, s.u, s.phi)
        pts = cell_polygons(result.lattice, u, scale).reshape(-1, 2)
        lo, hi = np.minimum(lo, pts.min(axis=0)), np.maximum(hi, pts.max(axis=0))
    return lo - 0.3, hi + 0.3


def _frame_figures(result, scale):
    """Yield one rendered snapshot figure per snapshot, all with the same size and limits."""
    lo, hi = _common_limits(result, scale)
    for s in result.snapshots:
        fig = plot_snapshot(result.lattice, s.u, s.phi, s.p, result.params, scale=scale)
        ax = fig.axes[0]
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        ax.set_title(f"after event {s.event} of {result.n_events}", fontsize=9)
        yield s, fig


def save_snapshot_frames(result, folder, *, scale: float = 5.0, dpi: int = 120) -> list[Path]:
    """Every snapshot of ``result`` as ``folder/frame-0000.png``, ``frame-0001.png``, ... (same
    size and axes limits, so any tool can make a movie of them). Returns the paths."""
    folder = Path(os.fspath(folder))
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, (_, fig) in enumerate(_frame_figures(result, scale)):
        path = folder / f"frame-{i:04d}.png"
        fig.savefig(path, format="png", dpi=dpi)
        paths.append(path)
    return paths


def save_snapshot_movie(
    result, path, *, fps: float = 3.0, scale: float = 5.0, dpi: int = 100
) -> Path:
    """The snapshots of ``result`` as an animated GIF at ``path`` (looping, ``fps`` frames per
    second, the last frame held three times as long). Returns the path."""
    import io as _io

    from PIL import Image

    path = Path(os.fspath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = []
    for _, fig in _frame_figures(result, scale):
        buf = _io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi)
        buf.seek(0)
        frames.append(Image.open(buf).convert("RGB"))
    if not frames:
        raise ValueError("the result has no snapshots")
    ms = int(round(1000.0 / fps))
    durations = [ms] * (len(frames) - 1) + [3 * ms]
    frames[0].save(
        path, format="GIF", save_all=True, append_images=frames[1:], duration=durations, loop=0
    )
    return path


def save_run_figures(
    result,
    folder,
    *,
    formats=("png", "pdf"),
    scale: float = 5.0,
    frames: bool = False,
    movie: bool = False,
) -> list[Path]:
    """Write the figures of one run into ``folder``: ``snapshot`` (final state, Fig. 3
    style), ``snapshots`` (up to four states), ``drying_curves`` (Fig. 2), ``delta_x``
    (Fig. 5) in each of ``formats``; with ``frames`` also ``frames/frame-NNNN.png``, with
    ``movie`` also ``snapshots.gif``. Returns the paths written."""
    folder = Path(os.fspath(folder))
    written = []
    final = result.snapshots[-1] if result.snapshots else None
    if final is not None:
        fig = plot_snapshot(result.lattice, final.u, final.phi, final.p, result.params, scale=scale)
        written += save_figure(fig, folder / "snapshot", formats)
        written += save_figure(
            plot_snapshot_series(result, scale=scale), folder / "snapshots", formats
        )
    written += save_figure(plot_drying_curves(result), folder / "drying_curves", formats)
    written += save_figure(plot_delta_x(result), folder / "delta_x", formats)
    if frames and final is not None:
        written += save_snapshot_frames(result, folder / "frames", scale=scale)
    if movie and final is not None:
        written.append(save_snapshot_movie(result, folder / "snapshots.gif", scale=scale))
    return written


def _ellipse(center, cov, delta_chi2, n=200):
    """``(n, 2)`` points of ``x^T cov^-1 x = delta_chi2`` around ``center``."""
    t = np.linspace(0.0, 2.0 * math.pi, n)
    L = np.linalg.cholesky(cov)
    return center + math.sqrt(delta_chi2) * (np.stack([np.cos(t), np.sin(t)], 1) @ L.T)


def plot_calibration(cal, profile=None, *, truth=None):
    """A calibration (:class:`jaxcrack.calibrate.Calibration`) in two panels.

    Left: relative deviations ``ln(K/K_est)``, ``ln(G/G_est)`` from the estimate; ``chi2 -
    chi2_min`` of the misfit ``profile`` (:func:`jaxcrack.calibrate.misfit_profile`, if given)
    at the levels of the 68, 95 and 99.7 % joint regions of two parameters (2.30, 6.18, 11.8),
    and the first two of these regions from the covariance (ellipses; where they match the
    contours the quadratic model holds), with ``truth = (K, G)`` if known. Right: the residual
    of each leading event in units of ``dp``, ``(p_pred - (p_obs - dp/2))/dp``, against the
    event index; an exact model stays inside the quantisation band ``[-1/2, 1/2]``.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10.0, 4.2), layout="constrained")
    ax, ar = fig.subplots(1, 2)
    c = np.asarray(cal.theta[:2], dtype=np.float64)
    C = np.asarray(cal.cov[:2, :2], dtype=np.float64)
    levels = (2.30, 6.18, 11.8)
    if profile is not None:
        chi2 = np.asarray(profile["chi2"], dtype=np.float64)
        X, Y = np.meshgrid(np.asarray(profile["log_K"]) - c[0], np.asarray(profile["log_G"]) - c[1])
        cs = ax.contour(X, Y, (chi2 - np.nanmin(chi2)).T, levels=levels, colors="0.3")
        ax.clabel(cs, fmt={lv: f"{lv:g}" for lv in levels}, fontsize=7)
    for lv, style in zip(levels[:2], ("-", "--"), strict=True):
        e = _ellipse(np.zeros(2), C, lv)
        ax.plot(e[:, 0], e[:, 1], style, color="C0", lw=1.2)
    ax.plot(0.0, 0.0, "o", color="C0", label="estimate (68/95 % ellipses)")
    if truth is not None:
        t = np.log(np.asarray(truth, dtype=np.float64)) - c
        ax.plot(t[0], t[1], "x", color="C3", ms=9, label="truth")
    ax.set_xlabel(rf"$\ln(\tilde K / \hat K)$,  $\hat K = {_tex_num(cal.K)}$")
    ax.set_ylabel(rf"$\ln(\tilde G / \hat G)$,  $\hat G = {_tex_num(cal.G)}$")
    ax.ticklabel_format(style="sci", scilimits=(-2, 2))
    ax.legend(fontsize=8, loc="best")
    ax.set_title(rf"$\chi^2$ = {cal.chi2:.3g}, {cal.dof} dof", fontsize=9)
    res = (np.asarray(cal.p_pred) - np.asarray(cal.p_obs) + 0.5 * cal.dp) / cal.dp
    ev = np.asarray(cal.events)
    ar.axhspan(-0.5, 0.5, color="0.9", label="quantisation interval")
    for kind, mk in (("onset", "s"), ("drying", "o"), ("rewetting", "^")):
        sel = np.array([k == kind for k in cal.kinds], dtype=bool)
        if np.any(sel):
            ar.plot(ev[sel], res[sel], mk, ms=4, ls="none", label=kind)
    ar.axhline(0.0, color="0.5", lw=0.8)
    ar.set_xlabel("event index")
    ar.set_ylabel(r"$(p^*_{\rm pred} - p_{\rm obs} + dp/2)\,/\,dp$")
    ar.legend(fontsize=8, loc="best")
    ar.set_title(f"{len(ev)} leading events of {cal.n_events} flips", fontsize=9)
    return fig


def save_figure(fig, path_without_ext, formats=("png", "pdf"), *, dpi: int = 150) -> list[Path]:
    """Write ``fig`` to ``path_without_ext.<fmt>`` for each format; parent folders are created.

    Returns:
      The paths written, in the order of ``formats``.
    """
    if isinstance(formats, str):
        formats = (formats,)
    base = Path(os.fspath(path_without_ext))
    base.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        fmt = fmt.lstrip(".").lower()
        path = base.with_name(f"{base.name}.{fmt}")
        fig.savefig(path, format=fmt, dpi=dpi)
        paths.append(path)
    return paths
