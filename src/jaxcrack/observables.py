"""Observables of a wet/dry configuration and the crack-path statistic ``c(L)``.

Everything here follows S. Kitsunezaki, Phys. Rev. E 87, 052805 (2013), Sec. V B:

- ``phi``: ``(M,)`` mask, ``1`` (or ``True``) for a dry cell and ``0`` for a wet one. Any leading
  batch axes are allowed (reductions run over the last axis), and ``jax.vmap`` works as well.
- Depths ``x_m`` are the reference centroid depths ``lattice.centroids[:, 0]`` below the free
  surface, in units of the cell edge.
- ``lattice`` is static (hashable by ``(nx, ny)``): pass it as a static argument to ``jax.jit``,
  e.g. ``jax.jit(observables, static_argnums=0)``.

Choice of the depth moments (DESIGN.md section 2). The paper prints
``X_k = (1/Ny) sum_m x_m^k phi_m`` and then uses ``X_0 ~ <h>`` and ``X_1 ~ <h^2>/2`` for a dry
layer of depth ``h(y)``. Those two identities hold only if each cell carries its area ``dV``, so
:func:`depth_moments` weights by ``dV`` by default; :func:`depth_moments_unweighted` gives the
form as printed (``X_0 = h/dV``). The ``X_0 < 1`` window of the ``alpha'`` fit (Fig. 6) therefore
means an average dry depth below one cell edge.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcrack._checks import check_positive, require_x64
from jaxcrack.lattice import TriangularLattice

__all__ = [
    "Observables",
    "observables",
    "dry_fraction",
    "max_depth",
    "depth_moments",
    "depth_moments_unweighted",
    "delta_x",
    "alpha_prime",
    "directed_predecessors",
    "min_path_sums",
    "c_of_L",
    "min_path",
]

# Centroid depths of edge neighbours differ by sqrt(3)/6 ~ 0.29; anything far below that is
# rounding, not a depth difference.
_DEPTH_TOL = 1e-9


# --------------------------------------------------------------------------------------------
# Configuration observables
# --------------------------------------------------------------------------------------------


class Observables(NamedTuple):
    """Scalar observables of one configuration (leaves are JAX scalars, or ``(...,)`` if batched).

    Attributes:
      dry_fraction: ``phi-bar``, the fraction of dry cells (dimensionless).
      X_max: deepest dry centroid over the thickness, ``max{x_m | phi_m = 1}/H`` (dimensionless).
      X_0: area-weighted zeroth depth moment, ``<h>`` for a dry layer (length).
      X_1: area-weighted first depth moment, ``<h^2>/2`` for a dry layer (length^2).
    """

    dry_fraction: jax.Array
    X_max: jax.Array
    X_0: jax.Array
    X_1: jax.Array


def _depths(lattice: TriangularLattice) -> np.ndarray:
    return np.asarray(lattice.centroids[:, 0], dtype=np.float64)


def _mask(phi) -> jax.Array:
    phi = jnp.asarray(phi)
    # Bool masks must become numbers for the weighted sums; keep float input exact.
    return phi.astype(jnp.result_type(float)) if phi.dtype == jnp.bool_ else phi


def dry_fraction(phi) -> jax.Array:
    """Fraction of dry cells, the paper's ``phi-bar = (1/M) sum_m phi_m``.

    Args:
      phi: ``(..., M)`` dry mask (bool or 0/1 float).

    Returns:
      ``(...,)`` float, dimensionless, in ``[0, 1]``.
    """
    require_x64()
    return jnp.mean(_mask(phi), axis=-1)


def max_depth(lattice: TriangularLattice, phi) -> jax.Array:
    """Depth of the deepest dry cell over the thickness, ``X_max = max{x_m | phi_m = 1} / H``.

    Args:
      lattice: the lattice (static).
      phi: ``(..., M)`` dry mask; a cell counts as dry where ``phi > 0``.

    Returns:
      ``(...,)`` float, dimensionless, in ``[0, 1)``; ``0`` when no cell is dry. Centroid depths
      are used, so a single dry top cell gives ``(sqrt(3)/6) / H``, not 0.
    """
    require_x64()
    x = jnp.asarray(_depths(lattice))
    dry = jnp.asarray(phi) > 0
    # Every centroid depth is > 0, so 0 is a safe "nothing dry" value for the max.
    return jnp.max(jnp.where(dry, x, 0.0), axis=-1) / lattice.H


def depth_moments(lattice: TriangularLattice, phi, weighted: bool = True):
    """Depth moments ``(X_0, X_1)`` of the dry region (paper, Sec. V B, definition of ``X_k``).

    With ``weighted=True`` (default, the choice used throughout jaxcrack)::

        X_k = (1/Ny) sum_m dV x_m^k phi_m,

    so that a dry layer of depth ``h`` (whole strips) has exactly ``X_0 = h`` and ``X_1 = h^2/2``,
    the identities ``X_0 ~ <h>``, ``X_1 ~ <h^2>/2`` the paper relies on. With ``weighted=False``
    the sum is as printed in the paper, without ``dV``; both moments are then larger by ``1/dV``
    (``X_0 = h/dV``) and ``2 X_1 - X_0^2`` is no longer a variance.

    Args:
      lattice: the lattice (static).
      phi: ``(..., M)`` dry mask (bool or 0/1 float).
      weighted: static Python bool, include the cell area ``dV``.

    Returns:
      ``(X_0, X_1)``, each ``(...,)`` float; units length and length^2 (cell edge = 1) when
      weighted.
    """
    require_x64()
    x = jnp.asarray(_depths(lattice))
    phi = _mask(phi)
    w = lattice.dV if weighted else 1.0
    X0 = w * jnp.sum(phi, axis=-1) / lattice.ny
    X1 = w * jnp.sum(phi * x, axis=-1) / lattice.ny
    return X0, X1


def depth_moments_unweighted(lattice: TriangularLattice, phi):
    """``(X_0, X_1)`` exactly as printed, ``X_k = (1/Ny) sum_m x_m^k phi_m`` (no area ``dV``).

    Equal to :func:`depth_moments` divided by ``dV = sqrt(3)/4``. Shapes as there.
    """
    require_x64()
    return depth_moments(lattice, phi, weighted=False)


def delta_x(X0, X1) -> jax.Array:
    """Roughness ``Delta X = sqrt(2 X_1 - X_0^2)`` (paper, Sec. V B), clipped at 0.

    For area-weighted moments of a single-valued dry front ``h(y)`` this is the standard
    deviation of ``h``; a flat front gives 0. Rounding (or the cell discretisation) can make
    ``2 X_1 - X_0^2`` slightly negative, hence the clip.

    Args:
      X0, X1: broadcastable arrays from :func:`depth_moments`.

    Returns:
      float array, units of length.
    """
    require_x64()
    X0 = jnp.asarray(X0)
    X1 = jnp.asarray(X1)
    return jnp.sqrt(jnp.maximum(2.0 * X1 - X0 * X0, 0.0))


def observables(lattice: TriangularLattice, phi) -> Observables:
    """All scalar observables of ``phi`` (area-weighted moments); jit with ``static_argnums=0``.

    Args:
      lattice: the lattice (static).
      phi: ``(..., M)`` dry mask.

    Returns:
      :class:`Observables` ``(dry_fraction, X_max, X_0, X_1)``.
    """
    require_x64()
    X0, X1 = depth_moments(lattice, phi)
    return Observables(dry_fraction(phi), max_depth(lattice, phi), X0, X1)


def alpha_prime(X0, DX, x0_max: float = 1.0):
    """Exponent ``alpha'`` of ``Delta X ~ X_0^alpha'`` by least squares on a log-log plot (Fig. 6).

    Post-processing in NumPy. Points are used where ``0 < X0 < x0_max`` and ``DX > 0`` (and both
    are finite); the paper fits ``X_0 < 1``, which with the area-weighted moments means an average
    dry depth under one cell edge.

    Args:
      X0: ``(n,)`` (any shape, flattened) zeroth moments.
      DX: same shape, ``Delta X`` values.
      x0_max: upper end of the fit window, ``> 0``.

    Returns:
      ``(alpha', stderr)`` as Python floats; ``stderr`` is the usual standard error of the slope,
      ``nan`` when exactly two points are used (no degrees of freedom left).

    Raises:
      ValueError: shapes differ, ``x0_max <= 0``, or fewer than 2 usable points.
    """
    require_x64()
    X0 = np.asarray(X0, dtype=np.float64).ravel()
    DX = np.asarray(DX, dtype=np.float64).ravel()
    if X0.shape != DX.shape:
        raise ValueError(f"X0 and DX must have the same size, got {X0.size} and {DX.size}")
    if not (np.isfinite(x0_max) and x0_max > 0):
        raise ValueError(f"x0_max must be > 0, got {x0_max!r}")
    ok = np.isfinite(X0) & np.isfinite(DX) & (X0 > 0) & (X0 < x0_max) & (DX > 0)
    n = int(ok.sum())
    if n < 2:
        raise ValueError(
            f"alpha_prime needs at least 2 points with 0 < X0 < x0_max (= {x0_max}) and DX > 0, "
            f"got {n}; raise x0_max or sample smaller X0"
        )
    u = np.log(X0[ok])
    v = np.log(DX[ok])
    du = u - u.mean()
    sxx = float(du @ du)
    if sxx == 0.0:
        raise ValueError("alpha_prime needs at least 2 distinct X0 values in the fit window")
    slope = float(du @ (v - v.mean())) / sxx
    if n == 2:
        return slope, float("nan")
    resid = v - v.mean() - slope * du
    stderr = float(np.sqrt((resid @ resid) / (n - 2) / sxx))
    return slope, stderr


# --------------------------------------------------------------------------------------------
# Directed paths and c(L)  (paper, Sec. V A-B, Eq. "cracking condition", Fig. 8)
# --------------------------------------------------------------------------------------------


@lru_cache(maxsize=32)
def _path_tables(lattice: TriangularLattice):
    """NumPy tables of the directed-path graph, derived from ``neighbors`` and centroid depths.

    Returns ``(pred, top, Lmax)``: ``pred`` ``(M, P)`` int, the edge neighbours of each cell with a
    strictly smaller centroid depth, padded with ``M`` (an index to an ``inf`` sentinel);
    ``top`` ``(M,)`` bool, where paths start; ``Lmax`` the number of cells on the longest path.
    """
    x = _depths(lattice)
    nbr = np.asarray(lattice.neighbors)
    M = lattice.num_cells
    valid = nbr >= 0
    shallower = valid & (x[np.where(valid, nbr, 0)] < x[:, None] - _DEPTH_TOL)
    P = max(int(shallower.sum(axis=1).max()), 1)
    pred = np.full((M, P), M, dtype=np.int64)
    for m in range(M):
        ps = nbr[m][shallower[m]]
        pred[m, : ps.size] = np.sort(ps)
    top = np.asarray(lattice.top_cells, dtype=bool)

    # Longest path ending at each cell; edges point strictly deeper, so depth order is a
    # topological order of the graph.
    longest = np.where(top, 1, 0)
    for m in np.argsort(x, kind="stable"):
        ps = pred[m][pred[m] < M]
        reach = longest[ps][longest[ps] > 0]
        if reach.size:
            longest[m] = max(longest[m], 1 + int(reach.max()))
    Lmax = int(longest.max())
    pred.setflags(write=False)
    top.setflags(write=False)
    return pred, top, Lmax


def directed_predecessors(lattice: TriangularLattice):
    """The directed-path graph used by :func:`min_path_sums`.

    A directed path starts at a top-surface cell and each next cell is an edge neighbour with a
    deeper centroid. On the triangular lattice this visits ``lattice.depth_level`` 0, 1, 2, ...
    in order: down cell of strip ``i`` -> either adjacent up cell of strip ``i`` -> the down cell
    of strip ``i+1`` below it; the longest path has ``2 (nx-1)`` cells.

    Returns:
      ``(pred, top)``: ``pred`` ``(M, P)`` int NumPy array (read-only), the possible previous cells
      of each cell, padded with ``M``; ``top`` ``(M,)`` bool, the admissible first cells.
    """
    require_x64()
    pred, top, _ = _path_tables(lattice)
    return pred, top


def _dp(lattice: TriangularLattice, gamma):
    """Min-plus dynamic programme over path length ``L`` (= depth level + 1 on this lattice).

    Returns ``(best, arg)``: ``best`` ``(Lmax, M)``, the minimal sum of gamma over directed paths
    of ``L`` cells ending at each cell (``inf`` where none ends); ``arg`` ``(Lmax - 1, M)``, the
    column of ``pred`` that realises it for ``L >= 2``.
    """
    pred_np, top_np, Lmax = _path_tables(lattice)
    gamma = jnp.asarray(gamma)
    if gamma.shape[-1] != lattice.num_cells:
        raise ValueError(f"gamma must have shape (M,) = ({lattice.num_cells},), got {gamma.shape}")
    dtype = jnp.result_type(gamma.dtype, float)
    gamma = gamma.astype(dtype)
    pred = jnp.asarray(pred_np)
    inf = jnp.asarray(jnp.inf, dtype)
    best1 = jnp.where(jnp.asarray(top_np), gamma, inf)

    # Indexing the sentinel column M returns inf, so padded predecessors never win.
    def step(best, _):
        ext = jnp.concatenate([best, jnp.full(best.shape[:-1] + (1,), inf)], axis=-1)
        cand = ext[..., pred]  # (..., M, P)
        k = jnp.argmin(cand, axis=-1)
        new = gamma + jnp.min(cand, axis=-1)
        return new, (new, k)

    _, (rest, arg) = jax.lax.scan(step, best1, None, length=Lmax - 1)
    best = jnp.concatenate([best1[None], rest], axis=0)
    return best, arg


def min_path_sums(lattice: TriangularLattice, gamma) -> jax.Array:
    """``S(L) = min_D sum_{m in D} gamma_m`` over directed paths ``D`` of ``L`` cells.

    Paths are those of :func:`directed_predecessors` (top surface, strictly deeper each step).
    Pure JAX (a ``lax.scan`` over ``L``), so it jits (``static_argnums=0``) and vmaps over gamma.

    Args:
      lattice: the lattice (static).
      gamma: ``(M,)`` surface energies ``gamma_m`` (scaled units, paper Eq. "scaled J").

    Returns:
      ``(2 (nx-1),)`` float, ``S(L)`` for ``L = 1 .. 2 (nx-1)``.
    """
    require_x64()
    best, _ = _dp(lattice, gamma)
    return jnp.min(best, axis=-1)


def c_of_L(lattice: TriangularLattice, gamma, dgamma) -> jax.Array:
    """Crack-path cost ``c(L)`` of the Griffith-like criterion (paper Eq. "cracking condition").

    ``c(L) dgamma = min_D (gamma_D(L) - 1 + dgamma)`` with ``gamma_D(L)`` the mean of gamma over a
    directed path ``D`` of ``L`` cells, i.e. ``c(L) = (S(L)/L - 1 + dgamma) / dgamma`` with ``S``
    from :func:`min_path_sums`. For ``gamma_m`` uniform in ``[1 - dgamma, 1 + dgamma]``
    ``c(1) ~ 0`` and ``c(L)`` grows towards 1 (Fig. 8 plots ``L/c(L)``).

    Args:
      lattice: the lattice (static).
      gamma: ``(M,)`` surface energies.
      dgamma: heterogeneity ``Delta gamma > 0`` (scalar; checked when concrete).

    Returns:
      ``(2 (nx-1),)`` float, dimensionless, for ``L = 1 .. 2 (nx-1)``.
    """
    require_x64()
    check_positive("dgamma", dgamma)
    S = min_path_sums(lattice, gamma)
    L = jnp.arange(1, S.shape[-1] + 1, dtype=S.dtype)
    return (S / L - 1.0 + dgamma) / dgamma


def min_path(lattice: TriangularLattice, gamma, L: int) -> np.ndarray:
    """One optimal directed path of ``L`` cells (the minimiser in :func:`min_path_sums`).

    NumPy post-processing (back-tracking the dynamic programme); not traceable.

    Args:
      lattice: the lattice.
      gamma: ``(M,)`` surface energies (concrete).
      L: path length, ``1 <= L <= 2 (nx-1)``.

    Returns:
      ``(L,)`` int array of cell indices, from the top-surface cell downwards.
    """
    require_x64()
    pred, _, Lmax = _path_tables(lattice)
    if isinstance(L, bool) or not isinstance(L, (int, np.integer)) or not 1 <= L <= Lmax:
        raise ValueError(f"L must be an integer in [1, {Lmax}], got {L!r}")
    best, arg = _dp(lattice, gamma)
    best = np.asarray(best)
    arg = np.asarray(arg)
    m = int(np.argmin(best[L - 1]))
    path = [m]
    for ell in range(L - 1, 0, -1):
        m = int(pred[m, arg[ell - 1, m]])
        path.append(m)
    return np.asarray(path[::-1], dtype=np.int64)
