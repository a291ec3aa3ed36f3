import math

import numpy as np
import pytest

from jaxcrack import TriangularLattice


@pytest.mark.parametrize("nx,ny", [(3, 3), (4, 5), (7, 6)])
def test_counts(nx, ny):
    lat = TriangularLattice(nx, ny)
    assert lat.num_vertices == nx * ny
    assert lat.num_cells == 2 * ny * (nx - 1)
    assert lat.cells.shape == (lat.num_cells, 3)
    assert lat.positions.shape == (nx * ny, 2)
    assert lat.centroids.shape == (lat.num_cells, 2)
    assert lat.neighbors.shape == (lat.num_cells, 3)
    assert lat.top_cells.sum() == ny
    assert lat.fixed_vertices.sum() == ny
    assert math.isclose(lat.H, math.sqrt(3) * (nx - 1) / 2)


def test_design_ordering():
    """The vertex and cell ordering of DESIGN.md section 1, written out by hand."""
    nx, ny = 4, 5
    lat = TriangularLattice(nx, ny)

    def v(i, j):
        return i * ny + (j % ny)

    for i in range(nx - 1):
        for j in range(ny):
            m = i * 2 * ny + 2 * j
            if i % 2 == 0:
                down = (v(i, j), v(i, j + 1), v(i + 1, j))
                up = (v(i + 1, j), v(i + 1, j + 1), v(i, j + 1))
            else:
                down = (v(i, j), v(i, j + 1), v(i + 1, j + 1))
                up = (v(i + 1, j), v(i + 1, j + 1), v(i, j))
            assert tuple(lat.cells[m]) == down
            assert tuple(lat.cells[m + 1]) == up
    n = 2 * ny + 3  # row 2, column 3
    assert np.allclose(lat.positions[n], [2 * math.sqrt(3) / 2, 3.0])
    assert np.allclose(lat.positions[ny + 1], [math.sqrt(3) / 2, 1.5])


def test_cells_are_equilateral_unit_triangles():
    lat = TriangularLattice(5, 4)
    B = lat.shape_gradients
    # Shape-function gradients sum to zero and reproduce a linear field exactly.
    assert np.allclose(B.sum(axis=1), 0.0, atol=1e-14)
    # Area from the gradients: |B|^2 summed = (sum of squared edge lengths)/(4 A^2) = 3/(4 A^2).
    area = np.sqrt(3.0 / (4.0 * np.einsum("mab,mab->m", B, B)))
    assert np.allclose(area, math.sqrt(3) / 4, rtol=1e-13)
    assert math.isclose(lat.dV, math.sqrt(3) / 4)


def test_neighbours_symmetric_and_periodic():
    lat = TriangularLattice(5, 4)
    nb = lat.neighbors
    for m in range(lat.num_cells):
        for n in nb[m][nb[m] >= 0]:
            assert m in nb[n]
            shared = set(lat.cells[m]) & set(lat.cells[n])
            assert len(shared) == 2
    counts = (nb >= 0).sum(axis=1)
    # Only top-surface cells and bottom up cells have a missing neighbour.
    bottom = (lat.strip == lat.nx - 2) & lat.is_up
    assert np.all(counts[lat.top_cells | bottom] == 2)
    assert np.all(counts[~(lat.top_cells | bottom)] == 3)
    # Periodic wrap: the first down cell of strip 0 neighbours the last up cell of that strip.
    assert 2 * lat.ny - 1 in nb[0]


def test_centroid_depths():
    lat = TriangularLattice(4, 3)
    s = math.sqrt(3) / 2
    expect = lat.strip * s + np.where(lat.is_up, 2 * s / 3, s / 3)
    assert np.allclose(lat.centroids[:, 0], expect)
    assert np.all((lat.centroids[:, 1] >= 0) & (lat.centroids[:, 1] < lat.ny))


def test_hashable_static():
    assert TriangularLattice(4, 4) == TriangularLattice(4, 4)
    assert hash(TriangularLattice(4, 4)) == hash(TriangularLattice(4, 4))
    assert TriangularLattice(4, 4) != TriangularLattice(4, 5)


@pytest.mark.parametrize("bad", [2, 0, -1, 3.0, "4", True])
def test_bad_sizes(bad):
    with pytest.raises(ValueError, match="nx"):
        TriangularLattice(bad, 4)
    with pytest.raises(ValueError, match="ny"):
        TriangularLattice(4, bad)


def test_volumetric_strain_has_one_constraint_per_strip():
    """The map u -> tr U (P1 displacements to per-cell strains) is square but has rank
    M - (nx - 1): in every strip the up cells' tr U sum to the down cells'. So at G = 0 the
    paper's ideal state (wet cells at U_i, dry cells expanded) exists only while each strip's dry
    cells include both orientations (docs/reproduction.md, disagreement 4)."""
    from jaxcrack.plot import volumetric_strain_np

    lat = TriangularLattice(7, 6)
    free = np.flatnonzero(~lat.fixed_vertices)
    cols = []
    for v in free:
        for a in range(2):
            u = np.zeros((lat.num_vertices, 2))
            u[v, a] = 1.0
            cols.append(volumetric_strain_np(lat, u))
    D = np.stack(cols, axis=1)
    assert D.shape == (lat.num_cells, lat.num_cells)
    assert np.linalg.matrix_rank(D) == lat.num_cells - (lat.nx - 1)
    tr = D @ np.random.default_rng(0).normal(size=D.shape[1])
    for k in range(lat.nx - 1):
        s = lat.strip == k
        np.testing.assert_allclose(tr[s & lat.is_up].sum(), tr[s & ~lat.is_up].sum(), atol=1e-12)
