"""The geometry of a drawn snapshot, in NumPy: per-cell strains, the triangles in plot
coordinates, the clusters of cells held together through shared edges, and the displacements
to draw where the energy leaves them free.

Behind :mod:`jaxcrack.plot` (which re-exports all but :func:`edge_clusters`). Plot coordinates: the
horizontal axis is ``y`` (periodic direction), the vertical axis is the depth ``x`` pointing down.
"""

from __future__ import annotations

import numpy as np

__all__ = ["volumetric_strain_np", "cell_polygons", "edge_clusters", "drawn_displacement"]


def _displacements(lattice, u) -> np.ndarray:
    """``u`` as a float64 ``(N, 2)`` array with the fixed bottom row set to 0 (the energy never
    reads it); a wrong shape raises ValueError naming ``u``."""
    u = np.asarray(u, dtype=np.float64)
    if u.shape != (lattice.num_vertices, 2):
        raise ValueError(f"u must have shape (N, 2) = ({lattice.num_vertices}, 2), got {u.shape}")
    return np.where(lattice.fixed_vertices[:, None], 0.0, u)


def volumetric_strain_np(lattice, u) -> np.ndarray:
    """``tr U_m`` per cell in NumPy, ``(M,)``, from vertex displacements ``u`` ``(N, 2)``.

    Same as :func:`jaxcrack.volumetric_strain` (bottom-row displacements taken as 0), without
    dispatching to JAX.
    """
    u = _displacements(lattice, u)
    uc = u[lattice.cells]  # (M, 3, 2)
    B = lattice.shape_gradients  # (M, 3, 2)
    return np.einsum("mai,mai->m", uc, B)


def cell_polygons(lattice, u=None, scale: float = 1.0) -> np.ndarray:
    """Triangles of the (deformed) lattice in plot coordinates, ``(M, 3, 2)``.

    Column 0 is ``y`` (horizontal), column 1 the depth ``x`` (plotted downward). Cells across the
    periodic seam are unwrapped: their vertices with ``y < ny/2`` are shifted by ``+ny`` so that
    each triangle is drawn whole, sticking out past ``y = ny`` instead of spanning the picture.

    Args:
      lattice: :class:`~jaxcrack.TriangularLattice`.
      u: ``(N, 2)`` displacements ``(u_x, u_y)`` or ``None`` for the reference lattice.
      scale: magnification of the displacements (the paper uses 5).
    """
    ref = lattice.positions[lattice.cells].copy()  # (M, 3, 2) as (x, y)
    y = ref[..., 1]
    seam = (y.max(axis=1) - y.min(axis=1)) > lattice.ny / 2
    y[seam] = np.where(y[seam] < lattice.ny / 2, y[seam] + lattice.ny, y[seam])
    if u is not None:
        ref = ref + float(scale) * _displacements(lattice, u)[lattice.cells]
    return ref[..., ::-1].copy()


def edge_clusters(lattice, mask) -> tuple[np.ndarray, np.ndarray]:
    """The clusters of the cells of ``mask`` that hang together through shared edges, and
    which of them are anchored (hold a cell with a vertex in the fixed bottom row).

    Only a shared edge transmits a force that pins two cells' relative motion; clusters that
    meet through single vertices (a hinge) or through cells outside ``mask`` can move rigidly
    against each other. With ``mask`` the wet cells this is what :func:`drawn_displacement`
    draws exactly; with ``mask`` the cells of nonzero stiffness (``b tr U <= 1``) it splits a
    late state into the bodies whose rigid motions cost no elastic energy
    (``scripts/late_bodies.py``).

    Args:
      lattice: :class:`~jaxcrack.TriangularLattice`.
      mask: ``(M,)`` boolean, the cells that count.

    Returns:
      ``(label, anchored)``: ``label (M,)`` int, the cluster of each cell of ``mask`` (numbered
      from 0) and -1 outside it; ``anchored (M,)`` bool, the cells of ``mask`` in an anchored
      cluster.
    """
    import scipy.sparse as sp
    import scipy.sparse.csgraph as csgraph

    mask = np.asarray(mask, dtype=bool)
    m = lattice.num_cells
    if mask.shape != (m,):
        raise ValueError(f"mask must have shape (M,) = ({m},), got {mask.shape}")
    nbr = lattice.neighbors
    a, k = np.nonzero((nbr >= 0) & mask[:, None])
    b = nbr[a, k]
    keep = mask[b]
    graph = sp.coo_matrix((np.ones(int(keep.sum())), (a[keep], b[keep])), shape=(m, m))
    _, raw = csgraph.connected_components(graph, directed=False)
    # The masked cells' clusters numbered 0, 1, ... (cells outside are singletons of raw).
    label = np.full(m, -1)
    label[mask] = np.unique(raw[mask], return_inverse=True)[1]
    bottom = mask & lattice.fixed_vertices[lattice.cells].any(axis=1)
    anchored = mask & np.isin(label, np.unique(label[bottom]))
    return label, anchored


def drawn_displacement(lattice, u, phi) -> np.ndarray:
    """Displacements to draw, ``(N, 2)``: ``u`` where the energy fixes it, smoothed elsewhere.

    A relaxed dry cell is expanded (``tr U >= 0``), where ``f_e = 0``, so it has no stiffness.
    The energy fixes the displacement only of the vertices of the wet cells that hang together
    through shared edges with the fixed bottom row. A vertex in dry cells only, or in a wet
    cluster that meets the rest through dry cells or single vertices (it can move rigidly at no
    cost), has one of many equal-energy displacements, and the solvers let it drift by several
    cell sizes at 80x80. Magnified for a snapshot, that draws the dry region far outside the
    layer. Those vertices are drawn at the harmonic extension of the others (each one at the
    mean of its lattice neighbours; the fixed row has ``u = 0``). The vertices of the attached
    wet cells keep their computed ``u``, so those cells are drawn exactly.

    Args:
      lattice: :class:`~jaxcrack.TriangularLattice`.
      u: ``(N, 2)`` computed displacements (scaled units).
      phi: ``(M,)`` dry mask (1/True dry).
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    u = _displacements(lattice, u)
    phi = np.asarray(phi)
    if phi.shape != (lattice.num_cells,):
        raise ValueError(f"phi must have shape (M,) = ({lattice.num_cells},), got {phi.shape}")
    fixed = lattice.fixed_vertices
    c = lattice.cells
    _, attached = edge_clusters(lattice, phi <= 0.5)
    given = fixed.copy()
    given[c[attached].ravel()] = True
    free = np.flatnonzero(~given)
    if free.size == 0:
        return u
    n = lattice.num_vertices
    e = sp.coo_matrix(
        (np.ones(c.size), (c.ravel(), np.roll(c, -1, axis=1).ravel())), shape=(n, n)
    ).tocsr()
    adj = ((e + e.T) > 0).astype(np.float64)
    lap = (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()
    known = np.flatnonzero(given)
    # Every vertex is connected through the lattice to the fixed row, so the block is
    # nonsingular.
    rhs = -(lap[free][:, known] @ u[known])
    u[free] = np.asarray(spla.spsolve(lap[free][:, free].tocsc(), rhs)).reshape(free.size, 2)
    return u
