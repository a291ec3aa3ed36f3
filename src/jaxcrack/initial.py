"""Initial conditions of a run: the start pressure, and initial dry regions (Sec. V C).

:func:`start_index` is the grid index a run starts from: one step below the analytic onset of
eq. (air invasion condition) (``start="onset"``) or 0 (``start="zero"``); it refuses a
``K + G`` below the hardness condition, where air never invades. :func:`initial_crack` builds
an initial crack and :func:`check_initial_phi` validates any initial dry region.
"""

from __future__ import annotations

import numpy as np

from . import analytic
from ._checks import check_range, require_x64
from .lattice import TriangularLattice

__all__ = ["check_initial_phi", "initial_crack", "start_index"]


def check_initial_phi(initial_phi, lattice, start, p_max, resume, p_start=None):
    """Validate an initial dry region: ``None`` or an ``(M,)`` mask of 0 and 1 (NumPy, float64).

    An initial dry region (an initial crack, Sec. V C of the paper) needs ``start="zero"`` (the
    uniaxial state of eq. (Ua) is not the relaxed state around it) and an explicit ``p_max``
    (the pristine onset pressure no longer bounds the run). ``p_start`` (``>= 0``, at most
    ``p_max``) is allowed only with it.
    """
    if initial_phi is None:
        if p_start is not None:
            raise ValueError("p_start is only used with initial_phi (an initial dry region)")
        return None
    if p_start is not None:
        check_range("p_start", p_start, 0.0, np.inf, closed=(True, False))
        if p_max is not None and p_start > p_max:
            raise ValueError(f"p_start = {p_start:g} exceeds p_max = {p_max:g}")
    if resume is not None:
        raise ValueError("initial_phi cannot be combined with resume (the resume point has phi)")
    phi = np.asarray(initial_phi, dtype=np.float64)
    if phi.shape != (lattice.num_cells,):
        raise ValueError(
            f"initial_phi must have shape ({lattice.num_cells},) (one value per cell), "
            f"got {phi.shape}"
        )
    if not np.all((phi == 0.0) | (phi == 1.0)):
        raise ValueError("initial_phi must hold only 0 (wet) and 1 (dry)")
    if phi.min() == 1.0:
        raise ValueError("initial_phi marks every cell dry; nothing is left to invade")
    if start != "zero":
        raise ValueError(
            f"initial_phi needs start='zero' (relax from the undeformed lattice), got {start!r}"
        )
    if p_max is None:
        raise ValueError(
            "initial_phi needs an explicit p_max: the pristine onset pressure does not bound a "
            "run that starts with a dry region"
        )
    return phi


def initial_crack(lattice: TriangularLattice, depth: float, y0: float | None = None):
    """A straight initial crack: an ``(M,)`` float 0/1 mask of a one-cell-wide directed path.

    The path starts at the top-surface cell nearest to ``y = y0`` (default the middle,
    ``ny/2``) and steps each time to the deeper edge neighbour whose centroid lies nearest to
    that vertical line, so it zigzags straight down like the one-dimensional paths of Fig. 8.
    It keeps the cells whose centroid depth is below ``depth`` (lattice units,
    ``0 < depth <= H``). Pass it as ``initial_phi`` to :func:`simulate`.
    """
    require_x64()
    check_range("depth", depth, 0.0, lattice.H, closed=(False, True))
    ny = lattice.ny
    y0 = ny / 2.0 if y0 is None else float(y0)
    x, y = lattice.centroids[:, 0], lattice.centroids[:, 1]
    off = np.abs((y - y0 + ny / 2.0) % ny - ny / 2.0)
    top = np.flatnonzero(lattice.top_cells)
    m = int(top[np.argmin(off[top])])
    phi = np.zeros(lattice.num_cells)
    while x[m] < depth:
        phi[m] = 1.0
        nb = lattice.neighbors[m][lattice.neighbor_mask[m]]
        nb = nb[x[nb] > x[m]]
        if nb.size == 0:  # the bottom strip
            break
        m = int(nb[np.argmin(off[nb])])
    return phi


def start_index(lattice, gamma_b, params, start):
    """Grid index to start from, shared by all lanes (the earliest lane's onset minus one)."""
    K, G, nu, dp = (float(params.K), float(params.G), params.nu, float(params.dp))
    gmin_all = np.min(gamma_b[:, lattice.top_cells], axis=1)
    gmin = float(np.min(gmin_all))
    drive = float(analytic.max_invasion_drive(K, G, nu))
    if np.any(drive < gmin_all):
        g_need = float(np.max(gmin_all))
        # eq. (hardness condition) with this gamma's smallest surface value in place of
        # 1 - dgamma, so the bound agrees with the drive it is compared with
        need = 2.0 * (1.0 + 1.0 / nu) ** nu * g_need
        raise ValueError(
            f"K + G = {K + G:g} is below the hardness condition for air invasion "
            f"(eq. hardness condition): p (1 + U_a(p)) never exceeds {drive:.6g} < min surface "
            f"gamma {g_need:.6g}, so air never invades. Need K + G >= about {need:.6g}."
        )
    if start == "zero":
        return 0
    n0 = analytic.onset_index(K, G, dp, gmin, nu)
    return max(n0 - 1, 0)
