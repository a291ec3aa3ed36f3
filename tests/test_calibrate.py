"""Inverse calibration (jaxcrack.calibrate): K and G recovered from simulated runs whose truth is
known, with standard errors that mean what they say; the Jacobian against finite differences;
the identifiability of a crack-like run; the command line and the hand-written format; bad input.
"""

import json

import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import calibrate, observation
from jaxcrack.cli import main

LAT = jc.TriangularLattice(16, 16)
IP = (1e4, 1e3, 1e-2)  # IP-like (large Gamma)
CRACK = (1e5, 2e4, 1e-3)  # crack-like (the Fig. 2 case)


@pytest.fixture(scope="module")
def ip_run():
    K, G, dg = IP
    # dp 100 times finer than the default: the quantisation of the pressures is small
    prm = jc.Params(K, G, dg, dp=dg / 500 / 100)
    return jc.simulate(LAT, jc.random_gamma(0, LAT, dg), prm, max_events=40, progress=False)


@pytest.fixture(scope="module")
def crack_run():
    K, G, dg = CRACK
    prm = jc.Params(K, G, dg)
    return jc.simulate(LAT, jc.random_gamma(0, LAT, dg), prm, max_events=10, progress=False)


def _truth(case):
    return np.log(case[:2])


def test_ip_like_fit_recovers_K_and_G_and_errors_shrink_with_events(ip_run):
    obs = observation.from_result(ip_run)
    assert ip_run.all_converged and obs.n_events == 40
    K, G, _ = IP
    full = calibrate.fit(obs, 3 * K, G / 3)  # off by 3 in both, and by 9 in K/G
    assert full.converged, full.message
    z = (full.theta - _truth(IP)) / full.stderr
    assert np.all(np.abs(z) < 3), z
    # The model is the simulation's own, so the leading events fall in their quantisation
    # intervals and chi2 is that of uniform errors (expectation dof).
    assert full.checks["within_quantisation_interval"] == len(full.events)
    assert full.chi2 < 3 * full.dof
    assert full.checks["observed_cell_unstable"] == obs.n_events
    few = calibrate.fit(obs, full.K, full.G, n_events=12)
    assert few.converged and len(few.events) < len(full.events)
    assert np.all(few.stderr > full.stderr), (few.stderr, full.stderr)
    assert np.all(np.abs((few.theta - _truth(IP)) / few.stderr) < 3)


def test_jacobian_equals_central_differences(ip_run):
    obs = observation.from_result(ip_run).head(12)
    th = _truth(IP) + np.array([0.01, -0.02])
    out = calibrate.residuals(obs, th)
    assert out["J"].shape == (len(out["events"]), 2) and np.all(np.isfinite(out["J"]))
    h = 1e-5
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        rp = calibrate.residuals(obs, th + e)["r"]
        rm = calibrate.residuals(obs, th - e)["r"]
        fd = (rp - rm) / (2 * h)
        np.testing.assert_allclose(out["J"][:, i], fd, rtol=1e-4, atol=1e-3 * np.max(np.abs(fd)))


def test_crack_like_run_fixes_K_plus_G_but_not_K_minus_G(crack_run):
    obs = observation.from_result(crack_run)
    lead = observation.leading_events(obs)
    # One big avalanche after the onset: few of the flips are leading events.
    assert 3 <= len(lead) <= obs.n_events // 2
    K, G, _ = CRACK
    cal = calibrate.fit(obs, 1.5 * K, G / 1.5)
    assert cal.converged, cal.message
    assert np.all(np.abs((cal.theta - _truth(CRACK)) / cal.stderr) < 3)
    ident = cal.identifiability()
    # The onset fixes K + G (eq. Ua); what separates K from G is much less certain.
    assert ident["rel_se_K_minus_G"] > 5 * ident["rel_se_K_plus_G"], ident
    assert ident["corr_logK_logG"] < -0.9, ident


def test_hand_written_directory_and_command_line(ip_run, tmp_path):
    obs = observation.from_result(ip_run).head(12)
    d = tmp_path / "observed"
    d.mkdir()
    np.savetxt(d / "gamma.txt", obs.gamma)
    rows = ["p,cell,dry"] + [
        f"{float(p)!r},{c},{s}" for p, c, s in zip(obs.p, obs.cell, obs.dry, strict=True)
    ]
    (d / "events.csv").write_text("\n".join(rows) + "\n")
    meta = {"lattice": {"nx": 16, "ny": 16}, "dp": obs.dp, "gamma_file": "gamma.txt"}
    (d / "observation.json").write_text(json.dumps(meta))
    back = observation.load(d)
    for name in ("gamma", "phi0", "cell", "dry", "p_index"):
        np.testing.assert_array_equal(getattr(back, name), getattr(obs, name))
    # A jaxcrack run directory gives the same observation.
    run_dir = jc.save_run(ip_run, tmp_path / "run")
    np.testing.assert_array_equal(
        observation.load(run_dir).cell, observation.from_result(ip_run).cell
    )

    K, G, _ = IP
    argv = ["calibrate", str(d), "--K0", str(1.2 * K), "--G0", str(G / 1.2), "--profile", "3"]
    assert main(argv + ["--formats", "png"]) == 0
    rec = json.loads((d / "calibration.json").read_text())
    assert rec["converged"] and rec["n_leading"] == len(observation.leading_events(obs))
    z = (np.array(rec["theta"]) - _truth(IP)) / np.array(rec["stderr"])
    assert np.all(np.abs(z) < 3)
    chi2 = np.array(rec["profile"]["chi2"])
    assert chi2.shape == (3, 3) and np.nanargmin(chi2) == 4  # the estimate is the grid minimum
    assert (d / "calibration.png").stat().st_size > 0


def test_bad_input_is_refused_with_the_problem_named(ip_run, capsys):
    obs = observation.from_result(ip_run)
    K, G, _ = IP
    cells = obs.cell.copy()
    deep = int(np.flatnonzero(~np.asarray(LAT.top_cells))[-1])  # a bottom cell, far from air
    cells[3] = deep
    with pytest.raises(ValueError, match="event 3: cell .* not on the wet side"):
        observation.observe(LAT, obs.gamma, cells, obs.dry, obs.p_index, obs.dp)
    with pytest.raises(ValueError, match="already dry"):
        observation.observe(LAT, obs.gamma, [obs.cell[0]] * 2, [1, 1], [5, 6], obs.dp)
    with pytest.raises(ValueError, match="event 2: p_index"):
        observation.observe(LAT, obs.gamma, obs.cell[:3], obs.dry[:3], [9, 9, 8], obs.dp)
    with pytest.raises(ValueError, match="informative"):
        calibrate.fit(obs.head(1), K, G)
    with pytest.raises(ValueError, match="K0"):
        calibrate.fit(obs, -1.0, G)
    with pytest.raises(ValueError, match="outside the valid range"):
        calibrate.fit(obs, 1.0, 1.0)  # below the hardness condition: air never invades
    with pytest.raises(ValueError, match="dgamma0"):
        calibrate.fit(obs, K, G, fit_dgamma=True)
    assert main(["calibrate", str(ip_run and "/nonexistent"), "--K0", "1e4", "--G0", "1e3"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_dgamma_is_fitted_when_the_normalised_disorder_is_known(ip_run):
    obs = observation.from_result(ip_run).head(20)
    K, G, dg = IP
    cal = calibrate.fit(obs, 1.3 * K, G / 1.3, fit_dgamma=True, dgamma0=1.2 * dg)
    assert cal.converged and cal.names == ("log_K", "log_G", "log_dgamma")
    z = (cal.theta - np.log([K, G, dg])) / cal.stderr
    assert np.all(np.abs(z) < 3), z
    assert abs(cal.dgamma / dg - 1) < 1e-3
