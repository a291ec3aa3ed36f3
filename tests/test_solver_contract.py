"""Every solver of the registry honours one contract, through relax, simulate and simulate_batch.

Three regimes on small lattices (crack-like, IP-like, shear band), each relaxed after one
surface flip. For every solver name: each RelaxInfo of the public ``relax`` (its own jit) is
consistent (int64 counters, ``converged`` exactly when ``grad_norm <= gtol`` and the state is
finite, ``grad_norm`` equal to the max-norm of the returned state's gradient); a converged
result lies below the warm start in J~; and the same name runs a whole (short) simulation
(tests/test_solver_simulate.py). For the solvers of BATCHED, the traced ``relax_free`` under an
outer ``jit`` + ``vmap`` over the three cases agrees with the loop of ``relax`` calls.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import analytic
from jaxcrack.mechanics import free_to_full, full_to_free, mechanical_energy
from jaxcrack.relaxation import relax_free
from jaxcrack.solvers import KEEPS_CONVERGED_START, REGISTRY

LAT = jc.TriangularLattice(6, 6)
# (K, G, dgamma): crack-like (Gamma small), IP-like, shear band (K = G, DESIGN.md section 3).
CASES = {"crack": (1e5, 2e4, 1e-3), "ip": (1e4, 1e3, 1e-2), "shear": (1e3, 1e3, 1e-3)}
GTOL = 1e-9
MAXITER = 3000
LIBRARY = ("jaxopt-lbfgs", "jaxopt-ncg", "optax-lbfgs")
# jit + vmap of relax_free against the loop: the default and auto-current (every stage of ours
# under vmap: the preconditioned L-BFGS, the current-stiffness Cholesky, the projected Newton,
# the continuation), plain projected Newton, and one library adapter. Every other solver is
# plain JAX while-loops, batched the same way (each compiles a batched program of its own,
# ~5-15 s). The pure-JAX Newton direction under vmap: test_newton_linear_solvers_agree.
BATCHED = ("auto", "auto-current", "newton", "jaxopt-lbfgs")


def _flip_states():
    """Per case: warm start u0 (the uniaxial state just above onset), phi with one surface
    cell dried, p, and Params."""
    out = []
    for K, G, dg in CASES.values():
        prm = jc.Params(K, G, dg)
        p = float(analytic.onset_pressure(K, G, dg)) + 2 * float(prm.dp)
        u0 = analytic.uniaxial_displacement(LAT, p, K, G)
        phi = jnp.zeros(LAT.num_cells).at[2].set(1.0)
        out.append((u0, phi, jnp.asarray(p), prm))
    return out


STATES = _flip_states()


def test_registry_lists_every_solver_name():
    assert tuple(REGISTRY) == jc.SOLVERS


@jax.jit
def _grad_norm_and_energies(u, u0, phi, p, prm):
    """max|dJ~/dx| at ``u`` and J~ at ``u`` and ``u0`` (compiled once for every solver)."""
    g = jax.grad(lambda x: mechanical_energy(LAT, free_to_full(LAT, x), phi, p, prm))(
        full_to_free(LAT, u)
    )
    energy = mechanical_energy(LAT, u, phi, p, prm), mechanical_energy(LAT, u0, phi, p, prm)
    return jnp.max(jnp.abs(g)), energy


def _check_info(info, u, phi, p, prm, u0):
    assert info.iterations.dtype == jnp.int64 and info.grad_evals.dtype == jnp.int64
    assert info.grad_norm.dtype == jnp.float64 and info.converged.dtype == jnp.bool_
    assert int(info.grad_evals) >= 1 and int(info.iterations) >= 0
    gn, (e, e0) = _grad_norm_and_energies(u, u0, phi, p, prm)
    # The reported norm is the state's own (library adapters recompute it; ours carry it).
    assert np.isclose(float(info.grad_norm), float(gn), rtol=1e-6, atol=1e-14)
    finite = bool(jnp.all(jnp.isfinite(u)))
    assert bool(info.converged) == (float(info.grad_norm) <= GTOL and finite)
    if bool(info.converged):
        assert float(e) < float(e0)


def _loop(solver):
    return [
        jc.relax(LAT, u0, phi, p, prm, solver=solver, gtol=GTOL, maxiter=MAXITER)
        for u0, phi, p, prm in STATES
    ]


@pytest.mark.parametrize("solver", jc.SOLVERS)
def test_relax_contract(solver):
    loop = _loop(solver)
    for (u0, phi, p, prm), (u, info) in zip(STATES, loop, strict=True):
        _check_info(info, u, phi, p, prm, u0)
    # Which regimes each solver converges in is measured in docs/benchmarks.md; the contract
    # only asks that it says so; the default and its first stage converge in all three.
    if solver in ("auto", "plbfgs", "auto-current"):
        assert all(bool(info.converged) for _, info in loop), solver

    # A converged state given back as the warm start: the solvers the driver trusts to keep it
    # (KEEPS_CONVERGED_START, used to skip the start relaxation) return it unchanged.
    for (_, phi, p, prm), (u, info) in zip(STATES, loop, strict=True):
        if solver in KEEPS_CONVERGED_START and bool(info.converged):
            u2, info2 = jc.relax(LAT, u, phi, p, prm, solver=solver, gtol=GTOL, maxiter=MAXITER)
            assert int(info2.iterations) == 0 and np.array_equal(np.asarray(u2), np.asarray(u))


def _relax_states_batched(opts):
    """``relax_free`` under ``jit(vmap)`` over the three STATES at once: ``(u (3, N, 2), info)``."""
    stack = jax.tree.map(lambda *xs: jnp.stack(xs), *STATES)

    @jax.jit
    @jax.vmap
    def batched(u0, phi, p, prm):
        x, info = relax_free(LAT, full_to_free(LAT, u0), phi, p, prm, opts)
        return free_to_full(LAT, x), info

    return batched(*stack)


@pytest.mark.parametrize("solver", BATCHED)
def test_relax_jit_vmap_equals_loop(solver):
    opts = jc.RelaxOptions(solver, GTOL, MAXITER)
    loop = _loop(solver)  # the relaxations test_relax_contract compiled
    ub, ib = _relax_states_batched(opts)
    for k, (u, info) in enumerate(loop):
        assert bool(ib.converged[k]) == bool(info.converged)
        if bool(info.converged):
            # vmap runs every lane for as long as the slowest one; a converged lane is frozen
            # by the while-loop masks, so it ends where the single run ended (the library
            # solvers' batched arithmetic rounds differently, so only to within ~gtol / k).
            np.testing.assert_allclose(np.asarray(ub[k]), np.asarray(u), rtol=0, atol=1e-9)
            if solver not in LIBRARY:  # ours follow the same path to the last bit
                assert int(ib.iterations[k]) == int(info.iterations)


def test_tunables_are_fields_of_the_compile_key():
    """A tunable of the traced code is a RelaxOptions field: changing it compiles anew and takes
    effect (the module globals it replaced were read once at trace time and then ignored)."""
    from jaxcrack.relaxation import _relax_jit

    u0, phi, p, prm = STATES[2]  # shear band: plbfgs alone needs more than 3 iterations
    base = jc.RelaxOptions("auto", GTOL, MAXITER)
    u_a, info_a = jc.relax(LAT, u0, phi, p, prm, options=base)
    n = _relax_jit._cache_size()
    u_b, info_b = jc.relax(LAT, u0, phi, p, prm, options=base.replace(auto_switch=3))
    assert _relax_jit._cache_size() == n + 1
    assert bool(info_a.converged) and bool(info_b.converged)
    # Stage 1 stopped after 3 iterations and Newton took over: another path to the minimum.
    assert int(info_b.iterations) != int(info_a.iterations)
    # Same options again: no new compilation.
    jc.relax(LAT, u0, phi, p, prm, options=jc.RelaxOptions("auto", GTOL, MAXITER, auto_switch=3))
    assert _relax_jit._cache_size() == n + 1
    with pytest.raises(ValueError, match="auto_switch"):
        jc.RelaxOptions(auto_switch=0)
    for bad in (-1, 2.5, "10"):
        with pytest.raises(ValueError, match="crawl_refresh must be an integer >= 0"):
            jc.RelaxOptions(crawl_refresh=bad)
        with pytest.raises(ValueError, match="crawl_lowrank must be an integer >= 0"):
            jc.RelaxOptions(crawl_lowrank=bad)
    for bad in (0, -1, 2.5, "3"):
        with pytest.raises(ValueError, match="crawl_patience must be an integer >= 1"):
            jc.RelaxOptions(crawl_patience=bad)
        with pytest.raises(ValueError, match="current_memory must be an integer >= 1"):
            jc.RelaxOptions(current_memory=bad)
    with pytest.raises(ValueError, match="solver must be one of"):
        jc.RelaxOptions("bfgs")


def _ends_where_auto_current_does(**change):
    """auto-current with ``change`` honours the contract on every contract state and ends
    where the default does: the same wet-cell margins, far below the 1e-6 between flips."""
    base = jc.RelaxOptions("auto-current", GTOL, MAXITER)
    for u0, phi, p, prm in STATES:
        u_a, i_a = jc.relax(LAT, u0, phi, p, prm, options=base)
        u_b, i_b = jc.relax(LAT, u0, phi, p, prm, options=base.replace(**change))
        _check_info(i_b, u_b, phi, p, prm, u0)
        assert bool(i_a.converged) and bool(i_b.converged)
        wet = np.asarray(phi) == 0
        s_a = np.asarray(jc.margins(LAT, u_a, p, jnp.ones(LAT.num_cells)))[wet]
        s_b = np.asarray(jc.margins(LAT, u_b, p, jnp.ones(LAT.num_cells)))[wet]
        np.testing.assert_allclose(s_b, s_a, rtol=0, atol=1e-10)


def test_auto_current_with_lowrank_rebuilds_reaches_the_same_minimum():
    """auto-current with crawl_lowrank (its rebuilds may keep the factorisation and add
    rank-one terms, tests/test_blockchol.py) honours the contract and ends where the default
    does: the same wet-cell margins, far below the 1e-6 between flips."""
    _ends_where_auto_current_does(crawl_lowrank=24)


def _shear_band_problem():
    """The shear-band contract state, where every stage of auto and auto-current runs: its
    Problem and its free-dof start."""
    from jaxcrack.relaxation import problem

    u0, phi, p, prm = STATES[2]
    return problem(LAT, phi, p, prm), full_to_free(LAT, u0)


def _record_lbfgs_calls(monkeypatch):
    """Wrap the solvers' L-BFGS so that every executed call appends ``(memory, maxiter)`` to
    the returned list (maxiter may be traced, so it is read at run time)."""
    from jaxcrack import lbfgs, solvers

    seen = []

    def recording(grad_fn, x0, gtol, maxiter, memory=lbfgs.MEMORY, **kw):
        jax.debug.callback(lambda m: seen.append((memory, int(m))), jnp.asarray(maxiter))
        return lbfgs.lbfgs_minimize(grad_fn, x0, gtol, maxiter, memory=memory, **kw)

    monkeypatch.setattr(solvers, "lbfgs_minimize", recording)
    return seen


def test_auto_current_memory_reaches_its_stages_and_the_same_minimum(monkeypatch):
    """current_memory is the L-BFGS memory of auto-current's current-stiffness stages, and
    only of those (every L-BFGS that auto runs keeps lbfgs.MEMORY); with the old memory (10)
    the relaxations end where the default (50) does: the same wet-cell margins."""
    from jaxcrack import lbfgs, solvers

    seen = _record_lbfgs_calls(monkeypatch)
    pb, x0 = _shear_band_problem()
    opts = jc.RelaxOptions("auto-current", GTOL, MAXITER, auto_switch=3, current_memory=23)
    solvers.solve(pb, x0, opts)
    memories = {mem for mem, _ in seen}
    assert 23 in memories and memories <= {23, lbfgs.MEMORY}, seen
    seen.clear()
    solvers.solve(pb, x0, opts.replace(solver="auto"))
    assert seen and {mem for mem, _ in seen} == {lbfgs.MEMORY}, seen
    monkeypatch.undo()
    # The default is 50 (session 16); 10, the memory before, ends at the same minimum.
    assert jc.RelaxOptions().current_memory == 50
    _ends_where_auto_current_does(current_memory=10)


def test_auto_current_patience_changes_no_converged_relaxation():
    """crawl_patience acts only where auto-current's last stage would stop unconverged: on
    the contract's states, which converge, the default (10) gives the result of 1 (the old
    rule) to the bit."""
    base = jc.RelaxOptions("auto-current", GTOL, MAXITER)
    assert base.crawl_patience == 10
    for u0, phi, p, prm in STATES:
        u_a, i_a = jc.relax(LAT, u0, phi, p, prm, options=base.replace(crawl_patience=1))
        u_b, i_b = jc.relax(LAT, u0, phi, p, prm, options=base)
        _check_info(i_b, u_b, phi, p, prm, u0)
        assert bool(i_a.converged) and bool(i_b.converged)
        np.testing.assert_array_equal(np.asarray(u_b), np.asarray(u_a))
        assert int(i_b.iterations) == int(i_a.iterations)
        assert int(i_b.grad_evals) == int(i_a.grad_evals)


@pytest.mark.parametrize("patience", [1, 2, 4])
def test_current_descent_patience_goes_on_from_where_a_failed_round_ended(monkeypatch, patience):
    """The loop of solvers._current_descent with a stand-in round (each round moves its start
    by 1 and spends 7 iterations; only rounds that start at 3 or beyond lower max|grad|, to
    below gtol). Patience 1 stops after the first failed round and keeps the warm start, as
    before; patience 2 stops after two failed rounds (from 0 and from 1) and still keeps the
    warm start; patience 4 goes on from where each failed round ended and converges at 4."""
    from jaxcrack import solvers
    from jaxcrack.contract import relax_info
    from jaxcrack.relaxation import problem

    u0, phi, p, prm = STATES[0]
    pb = problem(LAT, phi, p, prm)
    x0 = jnp.zeros(2 * LAT.num_free_vertices)
    starts = []

    def fake_round(pb, x, f, gn, opts, hinv, maxiter, crawl, start=None, memory=None):
        s = x if start is None else start
        jax.debug.callback(lambda v: starts.append(float(v)), s[0])
        end = s + 1.0
        progress = s[0] >= 3.0
        gn_end = jnp.where(progress, 0.5 * GTOL, 2 * gn)
        x2 = jnp.where(progress, end, x)
        gn2 = jnp.where(progress, gn_end, gn)
        info = relax_info(7, 9, gn_end, end, GTOL)
        return x2, jnp.where(progress, f - 1.0, f), gn2, progress, info, (end, f)

    monkeypatch.setattr(solvers, "_descent_round", fake_round)
    opts = jc.RelaxOptions("auto-current", GTOL, 1000, crawl_patience=patience)
    x, info = solvers._current_descent(pb, x0, opts, None, 1000, crawl=10, patience=patience)
    if patience < 4:
        assert starts == [float(k) for k in range(patience)]
        np.testing.assert_array_equal(np.asarray(x), np.asarray(x0))
        assert not bool(info.converged)
        assert int(info.iterations) == 7 * patience
    else:
        assert starts == [0.0, 1.0, 2.0, 3.0]
        np.testing.assert_array_equal(np.asarray(x), np.full_like(np.asarray(x0), 4.0))
        assert bool(info.converged) and int(info.iterations) == 28
        # One evaluation at the start, J~ once there and once after each round.
        assert int(info.grad_evals) == 2 + 4 * (9 + 1)


def test_newton_linear_solvers_agree():
    """The Newton direction from the pure-JAX block Cholesky (the default) and from SciPy's
    sparse LU on the host: the same minimum, to within what gtol allows, in a similar number of
    iterations, in each regime; and the block Cholesky also runs under vmap."""
    runs = {}
    for ls in jc.LINEAR_SOLVERS:
        opts = jc.RelaxOptions("newton", GTOL, MAXITER, linear_solver=ls)
        runs[ls] = [jc.relax(LAT, u0, phi, p, prm, options=opts) for u0, phi, p, prm in STATES]
    for case, (u0, phi, p, prm) in enumerate(STATES):
        (u_b, i_b), (u_s, i_s) = runs["blockchol"][case], runs["superlu"][case]
        _check_info(i_b, u_b, phi, p, prm, u0)
        assert bool(i_b.converged) == bool(i_s.converged), case
        if bool(i_s.converged):
            # The margins of wet cells decide the flips (u is not unique at the zero-stiffness
            # vertices of expanded dry cells): they agree far below the 1e-6 between flips.
            wet = np.asarray(phi) == 0
            s_b = np.asarray(jc.margins(LAT, u_b, p, jnp.ones(LAT.num_cells)))[wet]
            s_s = np.asarray(jc.margins(LAT, u_s, p, jnp.ones(LAT.num_cells)))[wet]
            np.testing.assert_allclose(s_b, s_s, rtol=0, atol=1e-10)
            assert abs(int(i_b.iterations) - int(i_s.iterations)) <= 2, case
    opts = jc.RelaxOptions("newton", GTOL, MAXITER, linear_solver="blockchol")
    ub, ib = _relax_states_batched(opts)
    for k, (u, info) in enumerate(runs["blockchol"]):
        assert bool(ib.converged[k]) == bool(info.converged)
        if bool(info.converged):
            np.testing.assert_allclose(np.asarray(ub[k]), np.asarray(u), rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="linear_solver must be one of"):
        jc.RelaxOptions(linear_solver="cholmod")


def test_auto_stage_3_is_current_stiffness_then_uniform_continuation():
    """auto's stage 3 (where Newton stalled: solvers._auto_rescue, then _auto_continue), composed
    as in auto's tail behind a Newton stage that stalled after 10 iterations: from each warm
    start it descends and converges, and it keeps to what is left of the maxiter budget after
    stage 1 (auto_switch iterations) and Newton's iterations, also when that is too little."""
    from jaxcrack.contract import relax_info
    from jaxcrack.relaxation import problem
    from jaxcrack.solvers import _auto_continue, _auto_rescue, fallback

    def stalled_newton(pb, x0, opts, previous):
        return x0, relax_info(10, 1, 1.0, x0, opts.gtol)

    tail = fallback(fallback(stalled_newton, _auto_rescue), _auto_continue)

    @functools.partial(jax.jit, static_argnums=0)
    def stage3(opts, u0, phi, p, prm):
        x, info = tail(problem(LAT, phi, p, prm), full_to_free(LAT, u0), opts)
        return x, info._replace(iterations=info.iterations - 10, grad_evals=info.grad_evals - 1)

    full = jc.RelaxOptions("auto", GTOL, MAXITER, auto_switch=1000)
    tight = jc.RelaxOptions("auto", GTOL, 1000 + 10 + 4, auto_switch=1000)
    for case, (u0, phi, p, prm) in enumerate(STATES):
        x, info = stage3(full, u0, phi, p, prm)
        _check_info(info, free_to_full(LAT, x), phi, p, prm, u0)
        assert bool(info.converged), case
        x, info = stage3(tight, u0, phi, p, prm)
        assert int(info.iterations) <= 4 + 1, (case, int(info.iterations))


def test_auto_current_with_contacts_in_the_operator_reaches_the_same_minimum():
    """contact_window gives cells just past the band of g their in-band block in the operator
    only: auto-current with it honours the contract and ends where the default does (the same
    wet-cell margins); a negative window is refused naming the option."""
    _ends_where_auto_current_does(contact_window=1.0)
    with pytest.raises(ValueError, match="contact_window must be >= 0"):
        jc.RelaxOptions(contact_window=-1.0)


def test_auto_current_refresh_every_caps_its_rounds_and_reaches_the_same_minimum(monkeypatch):
    """refresh_every caps each round of auto-current's current-stiffness stages (the L-BFGS
    runs between two rebuilds of the operator, those with current_memory pairs) at that many
    iterations, and only those; with it the relaxations end where the default does (the same
    wet-cell margins); a negative value is refused naming the option."""
    from jaxcrack import solvers

    seen = _record_lbfgs_calls(monkeypatch)
    pb, x0 = _shear_band_problem()
    opts = jc.RelaxOptions("auto-current", GTOL, MAXITER, auto_switch=40, current_memory=23)
    solvers.solve(pb, x0, opts)
    assert max(m for mem, m in seen if mem == 23) > 4, seen
    seen.clear()
    solvers.solve(pb, x0, opts.replace(refresh_every=4))
    budgets = [m for mem, m in seen if mem == 23]
    assert len(budgets) > 1 and max(budgets) <= 4, seen
    monkeypatch.undo()
    assert jc.RelaxOptions().refresh_every == 0
    _ends_where_auto_current_does(refresh_every=5)
    with pytest.raises(ValueError, match="refresh_every must be an integer >= 0"):
        jc.RelaxOptions(refresh_every=-1)
