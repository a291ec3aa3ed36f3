"""simulate_batch over several devices: two CPU devices forced in a subprocess (the device
count is fixed when jax initialises, so it cannot be changed inside this test process)."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import pytest

import jaxcrack as jc
from jaxcrack.step import seed_shards

_SCRIPT = textwrap.dedent(
    """
    import json, os
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import jaxcrack as jc
    from jaxcrack.invasion import Runner
    from jaxcrack.step import seed_shards

    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    # Three lanes over two devices: the second block holds one real lane and one idle copy.
    gammas = np.stack([np.asarray(jc.random_gamma(s, lat, 1e-3)) for s in range(3)])
    kw = dict(stop_depth=0.6, max_events=12, progress=False)
    runner = Runner(lat, gammas, prm, batched=True, stop_depth=0.6, max_events=12)
    while not runner.finished:
        runner.step()
    batch = runner.results()
    out = dict(
        devices=jax.local_device_count(),
        shards=seed_shards(3),
        state_devices=len(runner.state.u.sharding.device_set),
        lanes=[],
    )
    for b in range(3):
        single = jc.simulate(lat, gammas[b], prm, **kw)
        wet = single.phi == 0
        tr_b = np.asarray(jc.volumetric_strain(lat, batch[b].u))[wet]
        tr_s = np.asarray(jc.volumetric_strain(lat, single.u))[wet]
        out["lanes"].append(
            dict(
                reason=[batch[b].stop_reason, single.stop_reason],
                cells=[batch[b].events.cell.tolist(), single.events.cell.tolist()],
                p_index=[batch[b].events.p_index.tolist(), single.events.p_index.tolist()],
                margin_err=float(np.max(np.abs(batch[b].events.margin - single.events.margin))),
                strain_err=float(np.max(np.abs(tr_b - tr_s))),
                converged=bool(batch[b].all_converged),
            )
        )
    print("RESULT" + json.dumps(out))
    """
)


def test_lanes_on_two_forced_cpu_devices_equal_single_runs(tmp_path):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][-1]
    out = json.loads(line[len("RESULT") :])
    assert out["devices"] == 2
    assert out["shards"] == 2
    assert out["state_devices"] == 2  # the lane axis really lives on both devices
    for lane in out["lanes"]:
        assert lane["reason"][0] == lane["reason"][1]
        assert lane["cells"][0] == lane["cells"][1] and len(lane["cells"][0]) > 0
        assert lane["p_index"][0] == lane["p_index"][1]
        assert lane["margin_err"] <= 1e-10
        assert lane["strain_err"] <= 1e-9
        assert lane["converged"]


def test_seed_shards_on_one_device():
    if jax.local_device_count() != 1:
        pytest.skip("this process sees several devices; the subprocess test covers that case")
    assert seed_shards(8) == 1
    assert seed_shards(8, shard=True) == 1
    assert seed_shards(8, shard=False) == 1


def test_shard_option_is_checked():
    with pytest.raises(ValueError, match="shard must be None, True or False"):
        seed_shards(4, shard="yes")
    lat = jc.TriangularLattice(4, 4)
    prm = jc.Params(1e4, 1e3, 1e-3)
    g = jc.random_gamma(0, lat, 1e-3)[None]
    with pytest.raises(ValueError, match="shard"):
        jc.simulate_batch(lat, g, prm, max_events=1, shard=2, progress=False)
