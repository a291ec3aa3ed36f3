"""The bisecting pressure search (p_search="bisect") against stepping one grid pressure at a
time: the same flips at the same grid pressures, for far fewer relaxations."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc

LAT = jc.TriangularLattice(10, 10)
# IP-like with a fine pressure grid (dgamma/5000: events are hundreds of grid steps apart) and
# crack-like with the default grid (events mostly a few steps apart, avalanches at one p).
CASES = {
    "ip_fine_dp": (jc.Params(1e4, 1e3, 1e-2, dp=1e-2 / 5000), 20),
    "crack": (jc.Params(1e5, 2e4, 1e-3), 20),
}


def _runs(name):
    prm, n = CASES[name]
    gamma = jc.random_gamma(0, LAT, float(prm.dgamma))
    return [
        jc.simulate(LAT, gamma, prm, max_events=n, p_search=s, progress=False)
        for s in jc.P_SEARCHES
    ]


@pytest.mark.parametrize("name", list(CASES))
def test_bisect_finds_the_same_flips_as_stepping(name):
    step, bisect = _runs(name)
    assert step.n_events == bisect.n_events == CASES[name][1]
    assert step.all_converged and bisect.all_converged
    assert np.array_equal(step.events.cell, bisect.events.cell)
    assert np.array_equal(step.events.p_index, bisect.events.p_index)
    assert np.array_equal(step.events.dry, bisect.events.dry)
    # The relaxed states differ within gtol only (other warm starts): margins to ~1e-12.
    np.testing.assert_allclose(bisect.events.margin, step.events.margin, rtol=0, atol=1e-9)
    # Stepping relaxes once per grid step; bisecting about twice per doubling of the gap.
    gaps = np.diff(np.concatenate([[step.onset_index], step.events.p_index]))
    assert np.array_equal(step.events.p_steps, gaps)
    bound = np.where(gaps > 0, 2 * np.ceil(np.log2(np.maximum(gaps, 1))) + 2, 0)
    assert np.all(bisect.events.p_steps <= bound)
    if name == "ip_fine_dp":
        assert bisect.events.p_steps.sum() * 10 < step.events.p_steps.sum()


def test_bisect_stops_at_p_max_and_batches():
    prm, _ = CASES["ip_fine_dp"]
    gammas = jnp.stack([jc.random_gamma(s, LAT, float(prm.dgamma)) for s in range(2)])
    first = jc.simulate(LAT, gammas[0], prm, max_events=2, p_search="bisect", progress=False)
    # A p_max between two events: both searches stop there, at the same grid pressure.
    p_max = 0.5 * (first.events.p[0] + first.events.p[1])
    ends = [
        jc.simulate(LAT, gammas[0], prm, p_max=p_max, p_search=s, progress=False)
        for s in jc.P_SEARCHES
    ]
    for r in ends:
        assert r.stop_reason == "p_max" and r.n_events == 1
    assert ends[0].p == ends[1].p
    batch = jc.simulate_batch(LAT, gammas, prm, max_events=4, p_search="bisect", progress=False)
    for b in range(2):
        single = jc.simulate(
            LAT,
            gammas[b],
            prm,
            max_events=4,
            p_search="bisect",
            progress=False,
        )
        assert np.array_equal(batch[b].events.cell, single.events.cell)
        assert np.array_equal(batch[b].events.p_index, single.events.p_index)


def test_p_search_option():
    with pytest.raises(ValueError, match="p_search must be one of"):
        jc.RunOptions(p_search="golden")
    # Left out of the manifest at its default, so fingerprints of older runs hold.
    assert "p_search" not in jc.RunOptions().to_dict()
    assert jc.RunOptions(p_search="bisect").to_dict()["p_search"] == "bisect"
    assert jc.RunOptions.from_dict({"p_search": "bisect"}).p_search == "bisect"


def test_cli_run_records_p_search(tmp_path):
    import json

    from jaxcrack import cli

    out = tmp_path / "r"
    argv = ["run", "--nx", "10", "--ny", "10", "--max-events", "3", "--out", str(out)]
    assert cli.main([*argv, "--p-search", "bisect"]) == 0
    m = json.loads((out / "run.json").read_text())
    assert m["options"]["p_search"] == "bisect" and m["n_events"] == 3
    # Resuming with the other search is refused by name.
    assert cli.main(["resume", str(out), "--p-search", "step"]) == 2
