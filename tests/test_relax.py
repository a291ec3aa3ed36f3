import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import analytic

# tests/test_solver_contract.py relaxes every solver on this lattice with these options.
CONTRACT_LAT = jc.TriangularLattice(6, 6)
CONTRACT_OPTS = dict(gtol=1e-9, maxiter=3000)
# One tight gtol for the relaxations on 5x5 below: one compiled default-solver relaxation for
# all of them (it calls SciPy, so it compiles afresh in every process).
GTOL = 1e-11


def _perturbed_start(lat, p, K, G, nu, seed=1):
    ua = analytic.uniaxial_displacement(lat, p, K, G, nu)
    noise = 1e-4 * jax.random.normal(jax.random.key(seed), ua.shape)
    return ua, 0.8 * ua + noise


@pytest.mark.parametrize("nu", [2.0, 1.5])
@pytest.mark.parametrize("K,G,p", [(1e4, 1e3, 1.0), (1e5, 2e4, 1.002), (1e3, 1e3, 1.05)])
def test_all_wet_relaxes_to_uniaxial_Ua(nu, K, G, p):
    """eq. (Ua): u_xx = U_a, u_yy = u_xy = 0 in every cell, to 1e-9 relative."""
    lat = jc.TriangularLattice(5, 5)
    prm = jc.Params(K, G, 1e-3, nu=nu)
    ua, u0 = _perturbed_start(lat, p, K, G, nu)
    u, info = jc.relax(lat, u0, jnp.zeros(lat.num_cells), p, prm, gtol=GTOL)
    assert bool(info.converged)
    Ua = float(analytic.U_a(p, K, G, nu))
    U = jc.strain(lat, u)
    assert np.max(np.abs(U[:, 0, 0] / Ua - 1)) < 1e-9
    assert np.max(np.abs(U[:, 1, 1])) < 1e-9 * abs(Ua)
    assert np.max(np.abs(U[:, 0, 1])) < 1e-9 * abs(Ua)
    assert np.all(np.asarray(u)[lat.fixed_vertices] == 0)


@pytest.mark.parametrize(
    "solver",
    [
        "lbfgs",
        "plbfgs",
        "plbfgs-strip",
        "plbfgs-restart",
        "newton",
        "newton-tr",
        "jaxopt-lbfgs",
        "optax-lbfgs",
    ],
)
def test_solvers_agree_after_a_flip(solver):
    # The lattice, flipped cell, gtol and iteration cap of tests/test_solver_contract.py
    # (CONTRACT_*): the same compiled relaxations (through the persistent compilation cache).
    lat = CONTRACT_LAT
    K, G, p = 1e4, 1e3, 1.0
    prm = jc.Params(K, G, 1e-3)
    ua = analytic.uniaxial_displacement(lat, p, K, G)
    phi = jnp.zeros(lat.num_cells).at[2].set(1.0)
    ref, info_ref = jc.relax(lat, ua, phi, p, prm, solver="lbfgs", gtol=1e-12)
    assert bool(info_ref.converged)
    u, info = jc.relax(lat, ua, phi, p, prm, solver=solver, **CONTRACT_OPTS)
    assert bool(info.converged), info
    assert float(info.grad_norm) <= 1e-9
    assert int(info.grad_evals) >= int(info.iterations) >= 1
    tr_ref = jc.volumetric_strain(lat, ref)
    tr = jc.volumetric_strain(lat, u)
    # The dry cell loses the pore pressure and springs back towards tr U = 0 (it stays a little
    # compressed because its wet neighbours clamp it); the wet cells stay near U_a.
    Ua = float(analytic.U_a(p, K, G))
    assert Ua / 4 < float(tr_ref[2]) < 0
    wet = np.asarray(phi) == 0
    assert np.all(np.abs(np.asarray(tr_ref)[wet] / Ua - 1) < 0.2)
    assert np.max(np.abs(tr - tr_ref)) < 1e-7


def test_jaxopt_ncg_reports_its_state_honestly():
    """jaxopt's NonlinearCG stalls (DESIGN.md section 3); it must say so, not claim success."""
    lat = CONTRACT_LAT  # and CONTRACT_OPTS: the compiled relaxation of the contract test
    prm = jc.Params(1e4, 1e3, 1e-3)
    ua = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3)
    phi = jnp.zeros(lat.num_cells).at[0].set(1.0)
    u, info = jc.relax(lat, ua, phi, 1.0, prm, solver="jaxopt-ncg", **CONTRACT_OPTS)
    g = jax.jit(jax.grad(jc.mechanical_energy, argnums=1), static_argnums=0)(lat, u, phi, 1.0, prm)
    gn = float(jnp.max(jnp.abs(jnp.where(jnp.asarray(lat.fixed_vertices)[:, None], 0, g))))
    assert np.isclose(float(info.grad_norm), gn, rtol=1e-10)
    assert bool(info.converged) == (gn <= 1e-9)


def test_nonconvergence_is_flagged():
    lat = jc.TriangularLattice(5, 5)
    prm = jc.Params(1e4, 1e3, 1e-3)
    ua = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3)
    phi = jnp.zeros(lat.num_cells).at[0].set(1.0)
    for solver in ("lbfgs", "jaxopt-lbfgs", "optax-lbfgs"):
        _, info = jc.relax(lat, ua, phi, 1.0, prm, solver=solver, maxiter=3)
        assert not bool(info.converged)
        assert int(info.iterations) <= 3
        assert float(info.grad_norm) > 1e-9


def test_converged_start_costs_one_gradient():
    lat = jc.TriangularLattice(5, 5)
    prm = jc.Params(1e4, 1e3, 1e-3)
    ua = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3)
    _, info = jc.relax(lat, ua, jnp.zeros(lat.num_cells), 1.0, prm, gtol=GTOL)
    assert int(info.iterations) == 0 and int(info.grad_evals) == 1 and bool(info.converged)


@pytest.mark.parametrize("solver", ["auto", "newton"])
def test_relax_vmaps_over_phi(solver):
    """Under vmap (the Newton solver's host solve runs lane by lane) lanes equal single calls."""
    lat = jc.TriangularLattice(5, 5)
    prm = jc.Params(1e4, 1e3, 1e-3)
    ua = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3)
    phis = jnp.zeros((3, lat.num_cells)).at[jnp.arange(3), jnp.array([0, 2, 4])].set(1.0)
    batched, info = jax.vmap(lambda ph: jc.relax(lat, ua, ph, 1.0, prm, solver=solver, gtol=GTOL))(
        phis
    )
    assert bool(jnp.all(info.converged))
    for k in range(3):
        single, _ = jc.relax(lat, ua, phis[k], 1.0, prm, solver=solver, gtol=GTOL)
        tr_b = jc.volumetric_strain(lat, batched[k])
        tr_s = jc.volumetric_strain(lat, single)
        assert np.max(np.abs(tr_b - tr_s)) < 1e-8


def test_relax_vmaps_over_K():
    lat = jc.TriangularLattice(5, 5)
    phi = jnp.zeros(lat.num_cells).at[1].set(1.0)
    Ks = jnp.array([1e4, 3e4])

    def one(K):
        ua = analytic.uniaxial_displacement(lat, 1.0, K, 1e3)
        return jc.relax(lat, ua, phi, 1.0, jc.Params(K, 1e3, 1e-3), gtol=GTOL)[0]

    batched = jax.vmap(one)(Ks)
    for k, K in enumerate(Ks):
        assert np.allclose(batched[k], one(float(K)), rtol=0, atol=1e-12)


def test_bad_solver_options():
    lat = jc.TriangularLattice(4, 4)
    prm = jc.Params(1e4, 1e3, 1e-3)
    u = jnp.zeros((lat.num_vertices, 2))
    phi = jnp.zeros(lat.num_cells)
    with pytest.raises(ValueError, match="solver"):
        jc.relax(lat, u, phi, 1.0, prm, solver="newton-magic")
    with pytest.raises(ValueError, match="gtol"):
        jc.relax(lat, u, phi, 1.0, prm, gtol=-1.0)
    with pytest.raises(ValueError, match="maxiter"):
        jc.relax(lat, u, phi, 1.0, prm, maxiter=0)
    with pytest.raises(ValueError, match="u0"):
        jc.relax(lat, u[:-1], phi, 1.0, prm)
    with pytest.raises(ValueError, match="phi"):
        jc.relax(lat, u, phi[:-1], 1.0, prm)


def test_grad_through_relax_matches_finite_differences():
    """relax is differentiable in K and p (implicit function theorem at the minimum)."""
    lat = jc.TriangularLattice(5, 5)
    phi = jnp.zeros(lat.num_cells).at[jnp.array([0, 1])].set(1.0)
    ua = analytic.uniaxial_displacement(lat, 1.0, 1e4, 1e3)

    def wet_trace(K, p):
        u, _ = jc.relax(lat, ua, phi, p, jc.Params(K, 1e3, 1e-3), gtol=GTOL)
        return jnp.sum(jnp.where(phi == 0, jc.volumetric_strain(lat, u), 0.0))

    dK, dp = jax.grad(wet_trace, argnums=(0, 1))(1e4, 1.0)
    hK, hp = 10.0, 1e-4
    fdK = (wet_trace(1e4 + hK, 1.0) - wet_trace(1e4 - hK, 1.0)) / (2 * hK)
    fdp = (wet_trace(1e4, 1.0 + hp) - wet_trace(1e4, 1.0 - hp)) / (2 * hp)
    assert np.isclose(dK, fdK, rtol=1e-5) and np.isclose(dp, fdp, rtol=1e-5)
