"""Runs that start with a dry region (an initial crack, paper Sec. V C)."""

import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import initial_crack

LAT = jc.TriangularLattice(6, 8)


def test_initial_crack_mask_is_a_connected_column_from_the_surface():
    phi = initial_crack(LAT, 0.6 * LAT.H)
    dry = phi == 1.0
    assert dry.any() and dry[LAT.top_cells].any()
    assert np.all(LAT.centroids[dry, 0] < 0.6 * LAT.H)
    assert np.all(np.abs(LAT.centroids[dry, 1] - LAT.ny / 2) <= 0.5)
    # One cell per depth level: a one-dimensional path.
    assert len(set(LAT.depth_level[dry].tolist())) == int(dry.sum())
    # Every dry cell below the surface shares an edge with a shallower dry cell.
    for m in np.flatnonzero(dry & ~LAT.top_cells):
        nb = LAT.neighbors[m][LAT.neighbor_mask[m]]
        assert np.any(dry[nb] & (LAT.centroids[nb, 0] < LAT.centroids[m, 0]))
    with pytest.raises(ValueError, match="depth"):
        initial_crack(LAT, 0.0)
    with pytest.raises(ValueError, match="depth"):
        initial_crack(LAT, 2 * LAT.H)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(start="onset", p_max=1.0), "start='zero'"),
        (dict(start="zero"), "explicit p_max"),
        (dict(start="zero", p_max=1.0, p_start=-0.1), "p_start"),
        (dict(start="zero", p_max=1.0, p_start=2.0), "exceeds p_max"),
    ],
)
def test_initial_phi_options_are_checked(kw, match):
    prm = jc.Params(1e4, 1e3, 1e-3)
    g = jc.random_gamma(0, LAT, 1e-3)
    phi = initial_crack(LAT, 0.5 * LAT.H)
    with pytest.raises(ValueError, match=match):
        jc.simulate(LAT, g, prm, initial_phi=phi, progress=False, **kw)


def test_initial_phi_values_are_checked():
    prm = jc.Params(1e4, 1e3, 1e-3)
    g = jc.random_gamma(0, LAT, 1e-3)
    kw = dict(start="zero", p_max=1.0, progress=False)
    with pytest.raises(ValueError, match="shape"):
        jc.simulate(LAT, g, prm, initial_phi=np.zeros(3), **kw)
    with pytest.raises(ValueError, match="only 0"):
        jc.simulate(LAT, g, prm, initial_phi=np.full(LAT.num_cells, 0.5), **kw)
    with pytest.raises(ValueError, match="every cell dry"):
        jc.simulate(LAT, g, prm, initial_phi=np.ones(LAT.num_cells), **kw)
    with pytest.raises(ValueError, match="only used with initial_phi"):
        jc.simulate(LAT, g, prm, p_start=0.5, **kw)


# A nearly rigid lattice: strains ~ sqrt(p/K) ~ 1e-3.5 move margins by far less than the
# 3 dgamma by which p is set off the gamma range, so the flip rule reduces to p vs gamma_m.
RIGID = jc.Params(1e7, 1e6, 1e-3, dp=1e-4)
# The driver's handling of the initial dry region does not depend on the solver, and the
# minimum of this convex, nearly rigid case is unique: plain L-BFGS, whose compiled step (and
# start relaxation) the persistent cache holds (the default "auto" calls SciPy from the step
# and compiles afresh in every process).
RIGID_RUN = dict(start="zero", solver="lbfgs", progress=False)


def test_rigid_crack_heals_below_every_gamma():
    g = jc.random_gamma(1, LAT, RIGID.dgamma)
    phi0 = initial_crack(LAT, 0.5 * LAT.H)
    p = 1.0 - 3 * RIGID.dgamma
    res = jc.simulate(LAT, g, RIGID, initial_phi=phi0, p_start=p, p_max=p, **RIGID_RUN)
    assert res.stop_reason == "p_max"
    assert res.n_events == int(phi0.sum())
    assert np.all(res.events.dry == 0)  # every flip re-wets a crack cell
    assert sorted(res.events.cell.tolist()) == np.flatnonzero(phi0).tolist()
    assert np.all(res.phi == 0.0)
    assert np.all(res.events.p == pytest.approx(p, abs=1e-12))


def test_rigid_crack_grows_above_every_gamma():
    g = jc.random_gamma(2, LAT, RIGID.dgamma)
    phi0 = initial_crack(LAT, 0.5 * LAT.H)
    p = 1.0 + 3 * RIGID.dgamma
    res = jc.simulate(LAT, g, RIGID, initial_phi=phi0, p_start=p, p_max=p, **RIGID_RUN)
    assert res.stop_reason == "all_dry"
    assert np.all(res.events.dry == 1)
    assert res.n_events == LAT.num_cells - int(phi0.sum())
    assert res.all_converged
