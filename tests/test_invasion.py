import functools
import subprocess
import sys
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import invasion, step


def plain_invasion_percolation(lat, gamma, n_events):
    """Textbook IP without trapping: always invade the accessible cell of smallest gamma."""
    gamma = np.asarray(gamma)
    dry = np.zeros(lat.num_cells, bool)
    frontier = set(np.flatnonzero(lat.top_cells).tolist())
    order = []
    for _ in range(n_events):
        m = min(frontier, key=lambda c: gamma[c])
        order.append(m)
        dry[m] = True
        frontier.discard(m)
        frontier.update(int(q) for q in lat.neighbors[m] if q >= 0 and not dry[q])
    return order


def test_G0_flip_order_is_invasion_percolation_order():
    """Sec. IV: at G = 0 wet cells sit at U_i and the drying order does not depend on K."""
    lat = jc.TriangularLattice(6, 6)
    gamma = jc.random_gamma(3, lat, 1e-2)
    n = 30
    expected = plain_invasion_percolation(lat, gamma, n)
    for K in (1e4, 1e3):
        res = jc.simulate(lat, gamma, jc.Params(K, 0.0, 1e-2), max_events=n, progress=False)
        assert res.events.cell.tolist() == expected
        assert np.all(res.events.dry == 1)
        assert res.all_converged


def test_onset_start_equals_stepping_from_zero():
    lat = jc.TriangularLattice(6, 6)  # that of the other default-option runs here: one compile
    prm = jc.Params(1e4, 1e3, 0.1, dp=0.02)
    gamma = jc.random_gamma(1, lat, 0.1)
    a = jc.simulate(lat, gamma, prm, max_events=15, progress=False)
    b = jc.simulate(lat, gamma, prm, max_events=15, progress=False, start="zero")
    assert b.onset_index == 0 and a.onset_index > 40
    assert b.events.p_steps[0] > a.events.p_steps[0]
    assert a.events.cell.tolist() == b.events.cell.tolist()
    assert a.events.p_index.tolist() == b.events.p_index.tolist()
    assert a.events.dry.tolist() == b.events.dry.tolist()
    assert np.allclose(a.events.margin, b.events.margin, rtol=0, atol=1e-9)


def test_first_flip_at_analytic_onset():
    """eq. (air invasion condition): the first flip is the surface cell of smallest gamma, at the
    first grid pressure where p (1 + U_a(p)) >= min gamma."""
    lat = jc.TriangularLattice(6, 6)
    K, G, dg = 1e4, 1e3, 1e-3
    prm = jc.Params(K, G, dg)
    gamma = np.asarray(jc.random_gamma(5, lat, dg))
    res = jc.simulate(lat, gamma, prm, max_events=1, progress=False)
    top = np.flatnonzero(lat.top_cells)
    assert res.events.cell[0] == top[np.argmin(gamma[top])]
    n = res.events.p_index[0]
    dp = float(prm.dp)

    def drive(k):
        return k * dp * (1 + float(jc.analytic.U_a(k * dp, K, G))) - gamma[top].min()

    assert drive(n) >= 0 > drive(n - 1)
    p_onset = float(jc.analytic.onset_pressure(K, G, nu=2.0, gamma_min=gamma[top].min()))
    assert abs(res.events.p[0] - p_onset) <= dp


@pytest.mark.parametrize("K,G", [(1e4, 1e3), (1e5, 2e4)])
def test_tenfold_tighter_tolerance_leaves_events_unchanged(K, G):
    lat = jc.TriangularLattice(6, 6)
    gamma = jc.random_gamma(0, lat, 1e-3)
    prm = jc.Params(K, G, 1e-3)
    a = jc.simulate(lat, gamma, prm, max_events=15, progress=False)
    b = jc.simulate(lat, gamma, prm, max_events=15, progress=False, gtol=a.gtol / 10)
    assert a.events.cell.tolist() == b.events.cell.tolist()
    assert a.events.p_index.tolist() == b.events.p_index.tolist()
    assert np.allclose(a.events.margin, b.events.margin, rtol=0, atol=1e-8)
    assert a.all_converged and b.all_converged


def test_batch_lanes_equal_single_runs():
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gammas = jnp.stack([jc.random_gamma(s, lat, 1e-3) for s in range(3)])
    # Different stop events per lane: each lane stops on its own.
    batch = jc.simulate_batch(lat, gammas, prm, stop_depth=0.6, max_events=25, progress=False)
    # Lanes on two host threads (three lanes: one thread takes a second lane when its first
    # ends): each is the single run, bit for bit.
    threaded = jc.simulate_batch(
        lat, gammas, prm, stop_depth=0.6, max_events=25, progress=False, lanes="threads", workers=2
    )
    assert len(batch) == len(threaded) == 3
    for b in range(3):
        single = jc.simulate(lat, gammas[b], prm, stop_depth=0.6, max_events=25, progress=False)
        assert threaded[b].stop_reason == single.stop_reason
        for name in single.events._fields:
            assert np.array_equal(getattr(threaded[b].events, name), getattr(single.events, name))
        assert np.array_equal(threaded[b].u, single.u) and threaded[b].p == single.p
        assert batch[b].stop_reason == single.stop_reason
        assert batch[b].events.cell.tolist() == single.events.cell.tolist()
        assert batch[b].events.p_index.tolist() == single.events.p_index.tolist()
        assert np.allclose(batch[b].events.margin, single.events.margin, atol=1e-10)
        # Vertices bounded only by expanded dry cells have zero stiffness (f_e = 0 there), so
        # u itself is not unique; the strains of wet cells, which decide flips, are.
        wet = single.phi == 0
        tr_b = np.asarray(jc.volumetric_strain(lat, batch[b].u))[wet]
        tr_s = np.asarray(jc.volumetric_strain(lat, single.u))[wet]
        assert np.allclose(tr_b, tr_s, rtol=0, atol=1e-9)


def test_stop_conditions():
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = jc.random_gamma(0, lat, 1e-3)
    res = jc.simulate(lat, gamma, prm, stop_depth=0.5, progress=False)
    assert res.stop_reason == "stop_depth"
    assert res.observables.X_max[-1] >= 0.5 and np.all(res.observables.X_max[:-1] < 0.5)
    res = jc.simulate(lat, gamma, prm, stop_dry_fraction=0.05, progress=False)
    assert res.stop_reason == "stop_dry_fraction"
    assert res.observables.dry_fraction[-1] >= 0.05 > res.observables.dry_fraction[-2]
    res = jc.simulate(lat, gamma, prm, max_events=3, progress=False)
    assert res.stop_reason == "max_events" and res.n_events == 3
    p_first = res.events.p[0]
    res = jc.simulate(lat, gamma, prm, p_max=p_first + 2 * float(prm.dp), progress=False)
    assert res.stop_reason in ("p_max", "max_events") or res.n_events > 0
    assert np.all(res.events.p <= p_first + 2 * float(prm.dp) + 1e-15)
    assert res.p <= p_first + 2 * float(prm.dp) + 1e-15


def test_observables_and_snapshots_consistent():
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = jc.random_gamma(2, lat, 1e-3)
    res = jc.simulate(lat, gamma, prm, max_events=8, snapshot_every=4, progress=False)
    assert [s.event for s in res.snapshots] == [4, 8]
    phi = np.zeros(lat.num_cells)
    for k, (c, d) in enumerate(zip(res.events.cell, res.events.dry, strict=True)):
        phi[c] = d
        assert np.isclose(res.observables.dry_fraction[k], phi.mean())
        if k + 1 == 4:
            assert np.array_equal(res.snapshots[0].phi, phi)
    assert np.array_equal(res.phi, phi)
    assert res.versions["x64"] is True and "jax" in res.versions


def test_no_retrace_when_cells_flip():
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    jc.simulate(lat, jc.random_gamma(0, lat, 1e-3), prm, max_events=6, progress=False)
    opts = jc.RelaxOptions(jc.DEFAULT_SOLVER, jc.relax.__kwdefaults__["gtol"], None)
    stepped = step.compiled_advance(lat, opts, False, 1)  # one device, no shards
    assert stepped._cache_size() == 1
    jc.simulate(
        lat, jc.random_gamma(1, lat, 1e-3), jc.Params(2e4, 1e3, 1e-3), max_events=6, progress=False
    )
    assert stepped._cache_size() == 1


def test_nonconvergence_is_recorded_warned_and_can_stop():
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = jc.random_gamma(0, lat, 1e-3)
    with pytest.warns(RuntimeWarning, match="did not converge at event 0"):
        res = jc.simulate(lat, gamma, prm, max_events=2, maxiter=5, progress=False)
    assert not res.events.converged[0] and not res.all_converged
    with pytest.raises(jc.NonConvergenceError, match="event 0"):
        jc.simulate(
            lat, gamma, prm, max_events=2, maxiter=5, on_nonconvergence="raise", progress=False
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = jc.simulate(
            lat, gamma, prm, max_events=4, maxiter=5, on_nonconvergence="stop", progress=False
        )
    assert res.stop_reason == "nonconverged" and res.n_events == 1


def test_nonfinite_relaxation_stops_with_error(monkeypatch):
    lat = jc.TriangularLattice(5, 5)
    prm = jc.Params(1e4, 1e3, 1e-3)
    real = step.relax_state

    def poisoned(lattice, cfg, u, phi, p, params):
        u, info = real(lattice, cfg, u, phi, p, params)
        return jnp.where(jnp.sum(phi) > 1.5, jnp.nan, u), info

    monkeypatch.setattr(step, "relax_state", poisoned)
    # Empty throwaway caches in the driver (monkeypatch puts the real ones back): the poisoned
    # function is traced afresh, never enters the real caches, and does not evict the other
    # tests' compiled steps.
    monkeypatch.setattr(
        invasion, "compiled_relax", functools.cache(step.compiled_relax.__wrapped__)
    )
    monkeypatch.setattr(
        step, "_compiled_advance", functools.cache(step._compiled_advance.__wrapped__)
    )
    # The check is the driver's, whatever the solver: plain L-BFGS compiles fastest.
    with pytest.raises(FloatingPointError, match="event 1"):
        jc.simulate(
            lat,
            jc.random_gamma(0, lat, 1e-3),
            prm,
            max_events=5,
            gtol=1.01e-9,
            solver="lbfgs",
            progress=False,
        )


def test_soft_layer_below_hardness_condition_is_refused():
    lat = jc.TriangularLattice(5, 5)
    # 2 (1 + 1/2)^2 = 4.5: K + G = 4 can never be invaded.
    with pytest.raises(ValueError, match="hardness"):
        jc.simulate(lat, jc.random_gamma(0, lat, 1e-3), jc.Params(3.0, 1.0, 1e-3), progress=False)


def test_bad_run_inputs():
    lat = jc.TriangularLattice(5, 5)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = jc.random_gamma(0, lat, 1e-3)
    cases = [
        (dict(stop_depth=1.5), "stop_depth"),
        (dict(stop_depth=0.0), "stop_depth"),
        (dict(max_events=0), "max_events"),
        (dict(max_events=2.5), "max_events"),
        (dict(p_max=-1.0), "p_max"),
        (dict(p_max=0.5), "p_max"),
        (dict(snapshot_every=0), "snapshot_every"),
        (dict(solver="cg"), "solver"),
        (dict(on_nonconvergence="ignore"), "on_nonconvergence"),
        (dict(start="middle"), "start"),
    ]
    for kw, name in cases:
        with pytest.raises(ValueError, match=name):
            jc.simulate(lat, gamma, prm, progress=False, **kw)
    with pytest.raises(ValueError, match="gamma"):
        jc.simulate(lat, gamma[:-1], prm, progress=False)
    with pytest.raises(ValueError, match="gamma"):
        jc.simulate(lat, jnp.asarray(gamma).at[3].set(jnp.nan), prm, progress=False)
    with pytest.raises(ValueError, match="gamma"):
        jc.simulate_batch(lat, gamma, prm, progress=False)


def test_float32_is_refused():
    code = (
        "import jax, jaxcrack as jc\n"
        "lat = jc.TriangularLattice(4, 4)\n"
        "try:\n"
        "    jc.random_gamma(0, lat, 1e-3)\n"
        "except RuntimeError as e:\n"
        "    print('refused', 'jax_enable_x64' in str(e))\n"
    )
    env = {"JAX_ENABLE_X64": "0", "JAX_PLATFORMS": "cpu", "PATH": ""}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.stdout.strip() == "refused True", out.stderr
