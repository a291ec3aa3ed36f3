"""Every solver of the registry runs a whole (short) simulation and a two-lane simulate_batch
whose lanes equal the single runs (the relax side of the contract: test_solver_contract.py;
this half is a module of its own so that pytest-xdist runs the two halves side by side)."""

import numpy as np
import pytest

import jaxcrack as jc

# The IP-like case of tests/test_solver_contract.py.
K, G, DGAMMA = 1e4, 1e3, 1e-2
# Measured to converge on every event here; the others must only report what they reach.
CONVERGING = ("auto", "plbfgs", "auto-current", "plbfgs-strip")


@pytest.mark.parametrize("solver", jc.SOLVERS)
def test_every_solver_runs_through_simulate_and_simulate_batch(solver):
    prm = jc.Params(K, G, DGAMMA)
    lat = jc.TriangularLattice(5, 5)
    gammas = np.stack([np.asarray(jc.random_gamma(s, lat, DGAMMA)) for s in (0, 1)])
    kw = dict(max_events=3, solver=solver, progress=False)
    batch = jc.simulate_batch(lat, gammas, prm, **kw)
    for b in range(2):
        single = jc.simulate(lat, gammas[b], prm, **kw)
        assert single.n_events == 3 and single.solver == solver
        if solver in CONVERGING:
            assert single.all_converged and batch[b].all_converged, (solver, b)
        if not (single.all_converged and batch[b].all_converged):
            continue
        # Lanes start at the earliest lane's onset; a later-starting lane steps up to its own.
        assert np.array_equal(batch[b].events.cell, single.events.cell), (solver, b)
        assert np.array_equal(batch[b].events.p_index, single.events.p_index), (solver, b)
        np.testing.assert_allclose(batch[b].events.margin, single.events.margin, atol=1e-10)
