import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import analytic
from jaxcrack.mechanics import elastic_density


@pytest.mark.parametrize(
    "kw,name",
    [
        (dict(K=0.0), "K"),
        (dict(K=-1.0), "K"),
        (dict(G=-1.0), "G"),
        (dict(dgamma=0.0), "dgamma"),
        (dict(dgamma=1.0), "dgamma"),
        (dict(dgamma=float("nan")), "dgamma"),
        (dict(dp=0.0), "dp"),
        (dict(b=0.0), "b"),
        (dict(nu=1.0), "nu"),
        (dict(nu=0.5), "nu"),
    ],
)
def test_bad_params_name_the_parameter(kw, name):
    base = dict(K=1e4, G=1e3, dgamma=1e-3)
    base.update(kw)
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        jc.Params(**base)


def test_params_defaults_and_pytree():
    prm = jc.Params(1e4, 1e3, 1e-3)
    assert prm.nu == 2.0 and prm.b == 1e4 and math.isclose(prm.dp, 1e-3 / 500)
    leaves, tree = jax.tree_util.tree_flatten(prm)
    assert leaves == [1e4, 1e3, 1e-3, 1e-3 / 500]
    back = jax.tree_util.tree_unflatten(tree, leaves)
    assert (back.K, back.G, back.nu, back.b) == (1e4, 1e3, 2.0, 1e4)
    with pytest.warns(UserWarning, match="negative Poisson"):
        jc.Params(1e2, 400.0, 1e-3)


def test_random_gamma():
    lat = jc.TriangularLattice(5, 6)
    g = np.asarray(jc.random_gamma(3, lat, 0.1))
    assert g.shape == (lat.num_cells,) and g.dtype == np.float64
    assert g.min() >= 0.9 and g.max() <= 1.1
    assert np.array_equal(g, jc.random_gamma(3, lat, 0.1))
    assert np.array_equal(g, jc.random_gamma(jax.random.key(3), lat, 0.1))
    assert not np.array_equal(g, jc.random_gamma(4, lat, 0.1))
    for bad in (1.5, "3", True, -2, None):
        with pytest.raises(ValueError, match="seed"):
            jc.random_gamma(bad, lat, 0.1)
    with pytest.raises(ValueError, match="dgamma"):
        jc.random_gamma(0, lat, 1.5)


@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_U_a_is_stress_free_uniaxial_state(nu):
    """sigma_xx = df_e/dU_xx + p = 0 at U = diag(U_a, 0), from autodiff of eq. (fe)."""
    K, G, p = 1e4, 1e3, 1.01
    Ua = analytic.U_a(p, K, G, nu)

    def fe(uxx, uyy):
        tr = uxx + uyy
        dev2 = 0.5 * (uxx - uyy) ** 2
        return elastic_density(tr, dev2, K, G, nu, 1e8)

    assert np.isclose(jax.grad(fe, 0)(Ua, 0.0) + p, 0.0, atol=1e-12)
    assert np.isclose(fe(Ua, 0.0), analytic.fe_uniaxial(p, K, G, nu), rtol=1e-12)


@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_U_i_minimises_isotropic_energy(nu):
    K, G, p = 1e4, 1e3, 1.0
    Ui = analytic.U_i(p, K, nu)

    def j(tr):
        return elastic_density(tr, 0.0, K, G, nu, 1e8) + p * tr

    assert np.isclose(jax.grad(j)(Ui), 0.0, atol=1e-12)
    assert np.isclose(j(Ui) - p * Ui, analytic.fe_isotropic(p, K, nu), rtol=1e-12)


@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_onset_pressure_and_hardness(nu):
    dg = 1e-3
    K, G = 1e4, 1e3
    p = analytic.onset_pressure(K, G, dg, nu)
    assert np.isclose(p * (1 + analytic.U_a(p, K, G, nu)), 1 - dg, rtol=0, atol=1e-14)
    assert analytic.U_a(p, K, G, nu) > -nu / (nu + 1)  # the increasing branch
    # Softer layers need more suction (Sec. IV).
    assert analytic.onset_pressure(1e3, G, dg, nu) > p
    thr = float(analytic.hardness_threshold(dg, nu))
    assert np.isclose(thr, 2 * (1 + 1 / nu) ** nu * (1 - dg))
    assert bool(analytic.air_invades(thr * 1.001, 0.0, 1 - dg, nu))
    assert not bool(analytic.air_invades(thr * 0.999, 0.0, 1 - dg, nu))
    assert np.isnan(analytic.onset_pressure(thr * 0.999, 0.0, dg, nu))
    assert np.isfinite(analytic.onset_pressure(thr * 1.001, 0.0, dg, nu))


def test_onset_pressure_gradient_matches_implicit_derivative():
    K, G, dg = 1e4, 1e3, 1e-3
    p = float(analytic.onset_pressure(K, G, dg))
    Ua = float(analytic.U_a(p, K, G))
    # Implicit function theorem on F(p, K) = p (1 + U_a(p, K)) - (1 - dg).
    dF_dp = 1 + 1.5 * Ua
    dF_dK = p * (-Ua / (2 * (K + G)))
    expect = -dF_dK / dF_dp
    got = float(jax.grad(lambda k: analytic.onset_pressure(k, G, dg))(K))
    assert np.isclose(got, expect, rtol=1e-8)


@pytest.mark.parametrize("nu", [2.0, 1.5])
def test_gamma_parameter_two_forms_agree(nu):
    """Both sides of eq. (Gamma)."""
    K, G, dg, p = 1e4, 1e3, 1e-3, 1.004
    first = (1 + 1 / nu) * dg / (p * (analytic.U_a(p, K, G, nu) - analytic.U_i(p, K, nu)))
    assert np.isclose(analytic.gamma_parameter(K, G, dg, p, nu), first, rtol=1e-12)
    fa, fi = analytic.fe_uniaxial(p, K, G, nu), analytic.fe_isotropic(p, K, nu)
    Ua, Ui = analytic.U_a(p, K, G, nu), analytic.U_i(p, K, nu)
    definition = dg / (fa - fi + p * (Ua - Ui))
    assert np.isclose(analytic.gamma_parameter(K, G, dg, p, nu), definition, rtol=1e-12)


def test_g_nu_small_x_slope_and_monotone():
    for nu in (2.0, 1.5):
        x = 1e-7
        slope = (2 / (nu + 1)) ** (1 + 1 / nu) / 2
        assert np.isclose(analytic.g_nu(x, nu) / x, slope, rtol=1e-6)
        xs = jnp.linspace(0.01, 5, 50)
        assert np.all(np.diff(np.asarray(analytic.g_nu(xs, nu))) > 0)


def test_poisson_ratio_sign_change():
    nu = 2.0
    K = 1e3
    assert np.isclose(analytic.poisson_ratio(K, nu * (nu + 1) * K / 2, nu), 0.0, atol=1e-15)
    assert analytic.poisson_ratio(K, 0.0, nu) == 1.0
    assert analytic.poisson_ratio(K, 100.0, nu) > 0 > analytic.poisson_ratio(K, 4e3, nu)
