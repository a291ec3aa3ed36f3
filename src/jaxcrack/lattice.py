"""The triangular lattice: static geometry and index tables.

Convention (fixed, see DESIGN.md section 1):

- Vertex ``(i, j)``, row ``i = 0 .. nx-1`` (row 0 is the free top surface in contact with air,
  row ``nx-1`` the fixed bottom), column ``j = 0 .. ny-1``, periodic in y with period ``ny``.
  Vertex index ``n = i*ny + j``.
- Reference position ``x = i*sqrt(3)/2`` (depth from the top), ``y = j + (i % 2)/2``.
  Thickness ``H = sqrt(3)(nx-1)/2``. The unit of length is the cell edge.
- Strip ``i`` (rows ``i`` and ``i+1``) holds ``2*ny`` cells; for each ``j`` the *down* cell (an edge
  on row ``i``) and then the *up* cell (an edge on row ``i+1``): ``m = i*2*ny + 2*j + (0|1)``.
- Every cell is equilateral with area ``dV = sqrt(3)/4``.

The lattice holds NumPy arrays only. It is hashable by ``(nx, ny)`` so that it can be a static
argument of ``jax.jit``; the index tables enter compiled programs as constants.
"""

from __future__ import annotations

import math
import os
from functools import cached_property

import numpy as np

__all__ = ["TriangularLattice", "CELL_AREA", "run_memory_estimate", "check_run_memory"]

CELL_AREA = math.sqrt(3.0) / 4.0
_ROW = math.sqrt(3.0) / 2.0


# Host memory of a run on the CPU backend, measured with `jaxcrack run --max-events 1` on
# 2000x8 .. 32000x8 lattices (peak RSS 0.82, 1.25, 3.31 GB): about 5.4 KiB per cell over a
# fixed 0.7 GiB (jax, the compiled step). The lattice tables alone are about 0.8 KiB per cell.
_BYTES_PER_CELL = 5.5 * 1024
_BYTES_FIXED = 0.7 * 1024**3


def run_memory_estimate(nx: int, ny: int) -> int:
    """Bytes of host memory a run on an ``nx x ny`` lattice needs (CPU backend, rough)."""
    return int(_BYTES_FIXED + _BYTES_PER_CELL * 2 * int(ny) * (int(nx) - 1))


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - no sysconf
        return None


def check_run_memory(nx, ny, limit: int | None = None) -> None:
    """``ValueError`` with the estimate and the limit when a run on an ``nx x ny`` lattice would
    need more memory than this machine has (``limit``: bytes, default its physical memory),
    before anything is allocated."""
    nx, ny = _check_size("nx", nx), _check_size("ny", ny)
    limit = _physical_memory() if limit is None else int(limit)
    need = run_memory_estimate(nx, ny)
    if limit is not None and need > limit:
        raise ValueError(
            f"a {nx} x {ny} lattice ({2 * ny * (nx - 1)} cells) needs about "
            f"{need / 1024**3:.1f} GiB of memory (about {_BYTES_PER_CELL / 1024:.1f} KiB per "
            f"cell), more than the {limit / 1024**3:.1f} GiB of this machine; use a smaller "
            "lattice"
        )


def _check_size(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= 3, got {value!r}")
    if value < 3:
        raise ValueError(f"{name} must be an integer >= 3, got {value}")
    return int(value)


class TriangularLattice:
    """Triangular lattice of ``nx x ny`` vertices and ``M = 2 ny (nx-1)`` equilateral cells.

    Args:
      nx: number of vertex rows (depth direction), ``>= 3``.
      ny: number of vertex columns (periodic direction), ``>= 3``.

    Attributes (all NumPy arrays, reference configuration):
      positions: ``(N, 2)`` float, vertex ``(x, y)``; x is the depth below the top surface.
      cells: ``(M, 3)`` int, vertex indices of each cell (counter-clockwise order not assumed).
      centroids: ``(M, 2)`` float, cell centroids, ``y`` wrapped into ``[0, ny)``.
      neighbors: ``(M, 3)`` int, edge-sharing cells, ``-1`` where the edge lies on the top or
        bottom boundary.
      top_cells: ``(M,)`` bool, cells sharing an edge with the free surface (down cells of strip 0).
      fixed_vertices: ``(N,)`` bool, the bottom row (``u = 0`` there).
      shape_gradients: ``(M, 3, 2)`` float, gradients of the linear shape functions,
        ``B[m, a, beta] = d N_a / d x_beta`` on cell ``m``; the displacement gradient of cell m is
        ``sum_a u[cells[m, a], alpha] * B[m, a, beta]``.
      dV: cell area ``sqrt(3)/4``; H: thickness ``sqrt(3)(nx-1)/2``.
      vertex_corners: ``(N, 6)`` int32 (computed on first use), the corner-major flat indices
        ``a*M + m`` with ``cells[m, a] == n`` of every cell incident to vertex ``n``, padded with
        ``3*M`` (one past the last corner) where a vertex has fewer than 6 cells.
    """

    def __init__(self, nx: int, ny: int):
        self.nx = _check_size("nx", nx)
        self.ny = _check_size("ny", ny)
        self.num_vertices = self.nx * self.ny
        self.num_cells = 2 * self.ny * (self.nx - 1)
        self.num_free_vertices = (self.nx - 1) * self.ny
        self.dV = CELL_AREA
        self.H = _ROW * (self.nx - 1)
        self._build()

    # Equality by size only: everything else is a deterministic function of (nx, ny).
    def __hash__(self) -> int:
        return hash((TriangularLattice, self.nx, self.ny))

    def __eq__(self, other) -> bool:
        return isinstance(other, TriangularLattice) and (self.nx, self.ny) == (other.nx, other.ny)

    def __repr__(self) -> str:
        return f"TriangularLattice(nx={self.nx}, ny={self.ny})"

    def _build(self) -> None:
        nx, ny = self.nx, self.ny
        i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        self.positions = np.stack([i * _ROW, j + (i % 2) / 2.0], axis=-1).reshape(-1, 2)
        self.fixed_vertices = np.zeros(self.num_vertices, dtype=bool)
        self.fixed_vertices[(nx - 1) * ny :] = True

        cells = np.empty((nx - 1, ny, 2, 3), dtype=np.int64)
        # Unwrapped reference coordinates (y may exceed ny at the periodic seam) so that every
        # cell is a proper equilateral triangle for the shape functions.
        coords = np.empty((nx - 1, ny, 2, 3, 2))
        for si in range(nx - 1):
            for jj in range(ny):
                if si % 2 == 0:
                    down = ((si, jj), (si, jj + 1), (si + 1, jj))
                    up = ((si + 1, jj), (si + 1, jj + 1), (si, jj + 1))
                else:
                    down = ((si, jj), (si, jj + 1), (si + 1, jj + 1))
                    up = ((si + 1, jj), (si + 1, jj + 1), (si, jj))
                for t, tri in enumerate((down, up)):
                    for a, (vi, vj) in enumerate(tri):
                        cells[si, jj, t, a] = vi * ny + (vj % ny)
                        coords[si, jj, t, a] = (vi * _ROW, vj + (vi % 2) / 2.0)
        self.cells = cells.reshape(-1, 3)
        coords = coords.reshape(-1, 3, 2)

        cen = coords.mean(axis=1)
        cen[:, 1] = np.mod(cen[:, 1], ny)
        self.centroids = cen

        # Linear shape functions N_a(x) = c_a + B_a . x; solving [1 x y] C = I gives B.
        ones = np.ones((self.num_cells, 3, 1))
        A = np.concatenate([ones, coords], axis=-1)  # (M, 3, 3)
        Ainv = np.linalg.inv(A)  # columns: coefficients of N_a
        self.shape_gradients = np.transpose(Ainv[:, 1:, :], (0, 2, 1)).copy()  # (M, 3, 2)

        self.is_up = np.tile(np.array([False, True]), self.num_cells // 2)
        self.strip = np.repeat(np.arange(nx - 1), 2 * ny)
        self.top_cells = (self.strip == 0) & ~self.is_up

        edge_owner: dict[tuple[int, int], list[int]] = {}
        for m, tri in enumerate(self.cells):
            for a in range(3):
                e = tuple(sorted((int(tri[a]), int(tri[(a + 1) % 3]))))
                edge_owner.setdefault(e, []).append(m)
        nbr = -np.ones((self.num_cells, 3), dtype=np.int64)
        for m, tri in enumerate(self.cells):
            for a in range(3):
                e = tuple(sorted((int(tri[a]), int(tri[(a + 1) % 3]))))
                others = [c for c in edge_owner[e] if c != m]
                if others:
                    nbr[m, a] = others[0]
        # Keep the -1 padding at the end of each row.
        self.neighbors = np.sort(nbr, axis=1)[:, ::-1].copy()
        self.neighbor_mask = self.neighbors >= 0

    @cached_property
    def depth_level(self) -> np.ndarray:
        """``(M,)`` int: ``2*strip`` for down cells, ``2*strip + 1`` for up cells.

        Centroid depth increases strictly with the level; directed paths from the surface visit
        levels ``0, 1, 2, ...`` in order.
        """
        return 2 * self.strip + self.is_up.astype(np.int64)

    @cached_property
    def vertex_corners(self) -> np.ndarray:
        """``(N, 6)`` int32: vertex -> corner-major flat index ``a*M + m`` of its incident cells.

        Row ``n`` lists, in increasing order, the ``a*M + m`` with ``cells[m, a] == n``, padded
        with ``3*M``. Interior vertices have 6 cells, the top and bottom rows 3. The gradient of a
        sum of per-cell terms is then a *gather* of the per-corner forces
        ``concat(f_0, f_1, f_2, [0])`` (``f_a`` of shape ``(M,)``, one per corner) with this
        table and a sum over its 6 columns: the transpose of the cell gather ``u[cells]``
        without a scatter-add.
        """
        flat = self.cells.T.reshape(-1)
        order = np.argsort(flat, kind="stable")
        counts = np.bincount(flat, minlength=self.num_vertices)
        if counts.max() > 6:  # pragma: no cover - a triangular lattice has degree 6
            raise AssertionError("a vertex is in more than 6 cells")
        out = np.full((self.num_vertices, 6), 3 * self.num_cells, dtype=np.int32)
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(flat.size) - np.repeat(start, counts)
        out[flat[order], slot] = order
        return out
