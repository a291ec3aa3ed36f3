"""Every solver of the registry runs a whole (short) simulation, and for the solvers of BATCHED a
two-lane simulate_batch whose lanes equal the single runs (the relax side of the contract:
test_solver_contract.py; this half is a module of its own so that pytest-xdist runs the two
halves side by side)."""

import numpy as np
import pytest

import jaxcrack as jc

# The IP-like case of tests/test_solver_contract.py.
K, G, DGAMMA = 1e4, 1e3, 1e-2
# Measured to converge on every event here; the others must only report what they reach.
CONVERGING = ("auto", "plbfgs", "auto-current", "plbfgs-strip")
# simulate_batch against simulate: the default and auto-current (every stage of ours vmapped
# in the event step, among them the projected Newton with its host solve run lane by lane) and
# one library adapter. The others are plain JAX while-loops, vmapped the same way, or (plain
# "newton", whose relaxation under jit + vmap test_solver_contract.py checks) that same host
# solve; each batched event step is a compile of its own (~10-20 s).
BATCHED = ("auto", "auto-current", "jaxopt-lbfgs")

LAT = jc.TriangularLattice(5, 5)
GAMMAS = np.stack([np.asarray(jc.random_gamma(s, LAT, DGAMMA)) for s in (0, 1)])


def _single(solver, b):
    kw = dict(max_events=3, solver=solver, progress=False)
    single = jc.simulate(LAT, GAMMAS[b], jc.Params(K, G, DGAMMA), **kw)
    assert single.n_events == 3 and single.solver == solver
    if solver in CONVERGING:
        assert single.all_converged, (solver, b)
    return single


@pytest.mark.parametrize("solver", jc.SOLVERS)
def test_every_solver_runs_through_simulate(solver):
    for b in range(2):
        _single(solver, b)


@pytest.mark.parametrize("solver", BATCHED)
def test_simulate_batch_lanes_equal_single_runs(solver):
    prm = jc.Params(K, G, DGAMMA)
    batch = jc.simulate_batch(LAT, GAMMAS, prm, max_events=3, solver=solver, progress=False)
    for b in range(2):
        single = _single(solver, b)  # the compiled step of test_every_solver_runs_through_simulate
        assert batch[b].n_events == 3 and batch[b].solver == solver
        if solver in CONVERGING:
            assert batch[b].all_converged, (solver, b)
        if not (single.all_converged and batch[b].all_converged):
            continue
        # Lanes start at the earliest lane's onset; a later-starting lane steps up to its own.
        assert np.array_equal(batch[b].events.cell, single.events.cell), (solver, b)
        assert np.array_equal(batch[b].events.p_index, single.events.p_index), (solver, b)
        np.testing.assert_allclose(batch[b].events.margin, single.events.margin, atol=1e-10)
