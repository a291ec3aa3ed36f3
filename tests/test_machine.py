"""The per-lane state machine (jaxcrack.machine, simulate_batch(lanes="machine")): each lane
makes the flips of its own single-lane run, whatever the other lanes do."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc


def _same_run(m, s, lat):
    """A machine lane ``m`` against the single-lane run ``s`` of its gamma: the same flips,
    margins and stop, and the same strains in the wet cells (u itself is not unique where only
    expanded dry cells hold a vertex: they have zero stiffness)."""
    assert m.stop_reason == s.stop_reason
    assert m.n_events == s.n_events > 0
    for name in ("cell", "dry", "p_index", "converged"):
        assert np.array_equal(getattr(m.events, name), getattr(s.events, name)), name
    # Batched lanes all start at the earliest lane's onset, so only the first event's search
    # may take more pressure steps than the single run's.
    assert np.array_equal(m.events.p_steps[1:], s.events.p_steps[1:])
    assert np.allclose(m.events.margin, s.events.margin, rtol=0, atol=1e-9)
    assert m.p == s.p and np.array_equal(m.phi, s.phi)
    wet = s.phi == 0
    tr_m = np.asarray(jc.volumetric_strain(lat, m.u))[wet]
    tr_s = np.asarray(jc.volumetric_strain(lat, s.u))[wet]
    assert np.allclose(tr_m, tr_s, rtol=0, atol=1e-8)


@pytest.mark.parametrize(
    "K, G, dgamma, p_search, transitions, runs",
    [
        # IP-like: 6 runs on 4 lanes, so that lanes that end take the runs not yet started
        (1e4, 1e3, 1e-2, "step", "loop", 6),
        # crack-like (the Fig. 2 parameters), with the transitions of an accelerator
        (1e5, 2e4, 1e-3, "bisect", "vmap", 4),
        # the first stages' trips lane by lane, over the evaluating lanes only, with refill
        (1e5, 2e4, 1e-3, "bisect", "lanes", 6),
    ],
)
def test_machine_lanes_make_the_flips_of_single_runs(K, G, dgamma, p_search, transitions, runs):
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(K, G, dgamma)
    B = 4
    gammas = jnp.stack([jc.random_gamma(s, lat, dgamma) for s in range(runs)])
    # Lanes stop on different conditions and at different events: each on its own. "auto"
    # has an L-BFGS first stage, which the machine runs trip by trip.
    opts = jc.RunOptions(stop_depth=0.6, max_events=20, p_search=p_search, solver="auto")
    r = jc.Runner(lat, gammas, prm, options=opts, batched=True, machine=transitions, slots=B)
    calls = 0
    while not r.finished:
        new = r.step()
        calls += 1
        # A call gives each lane at most one event, and some lane one (unless all are done).
        lanes = [e.lane for e in new]
        assert len(lanes) == len(set(lanes)) and (lanes or r.finished)
    batch = r.results()
    assert len(batch) == runs and calls >= max(x.n_events for x in batch)
    assert r._slots.next_run == runs  # every run started
    for b in range(runs):
        single = jc.simulate(lat, gammas[b], prm, **opts.to_dict(), progress=False)
        _same_run(batch[b], single, lat)
    # Each trip iterates at most every lane; the flip relaxations alone take this many
    # lane-iterations (their first stages), the pressure-search relaxations more.
    st = jax.device_get(r.state.stats)
    flip_iterations = sum(int(x.events.iterations.sum()) for x in batch)
    assert flip_iterations <= int(st.iterating) <= B * int(st.trips)
    assert 0 < int(st.evals) <= int(st.lockstep_evals)
    assert int(st.transitions) >= sum(x.n_events for x in batch)


def test_machine_runs_the_later_stages_of_auto():
    # With a first stage of 3 iterations, auto's Newton and rescue stages run in the lanes'
    # transitions; the runs are still those of the single-lane step.
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-2)
    gammas = jnp.stack([jc.random_gamma(s, lat, 1e-2) for s in range(2)])
    ro = jc.RelaxOptions("auto", auto_switch=3)
    opts = jc.RunOptions(max_events=6, solver="auto")
    r = jc.Runner(lat, gammas, prm, options=opts, batched=True, machine=True, relax_options=ro)
    while not r.finished:
        r.step()
    for b, m in enumerate(r.results()):
        s = jc.Runner(lat, gammas[b], prm, options=opts, relax_options=ro)
        while not s.finished:
            s.step()
        single = s.results()[0]
        _same_run(m, single, lat)
        assert np.any(single.events.iterations > 3)  # the later stages did run


# newton alone stalls on some of these events, in the single run as in the machine (the
# comparison includes the converged flags).
@pytest.mark.filterwarnings("ignore:lane .* did not converge:RuntimeWarning")
@pytest.mark.parametrize("solver", ["plbfgs-strip", "lbfgs", "newton"])
def test_machine_runs_every_kind_of_solver(solver):
    # plbfgs-strip: a first stage whose operator is built at the warm start; lbfgs: one
    # without a preconditioner; newton: no L-BFGS first stage, so each lane's event is made
    # whole in its transition.
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gammas = jnp.stack([jc.random_gamma(s, lat, 1e-3) for s in range(2)])
    kw = dict(max_events=8, progress=False, solver=solver)
    batch = jc.simulate_batch(lat, gammas, prm, lanes="machine", **kw)
    for b in range(2):
        _same_run(batch[b], jc.simulate(lat, gammas[b], prm, **kw), lat)


def test_machine_refuses_what_it_cannot_do():
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = jc.random_gamma(0, lat, 1e-3)
    with pytest.raises(ValueError, match="batched=True"):
        jc.Runner(lat, gamma, prm, machine=True)
    with pytest.raises(ValueError, match="slots is for lanes='machine' only"):
        jc.simulate_batch(lat, gamma[None], prm, slots=2)
    with pytest.raises(ValueError, match="slots needs machine=True"):
        jc.Runner(lat, gamma[None], prm, batched=True, machine=True, slots=0)
    with pytest.raises(ValueError, match="machine must be a bool or one of"):
        jc.Runner(lat, gamma[None], prm, batched=True, machine="threads")
    with pytest.raises(ValueError, match="shard=True"):
        jc.simulate_batch(lat, gamma[None], prm, lanes="machine", shard=True)
    with pytest.raises(ValueError, match="lanes must be one of"):
        jc.simulate_batch(lat, gamma[None], prm, lanes="lockstep")
