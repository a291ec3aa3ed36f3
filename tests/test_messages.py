"""Bad input named, not crashed on (issue 14): seeds out of range, numeric options with negative
values, config files that are not UTF-8 or spell a key twice, unreadable gamma text files,
Params with booleans, energy with a wrong-shape phi, gamma outside its disorder range, dp
larger than dgamma, `| head`, --seeds into a run directory, edited run directories, the
(p-1)/dgamma of sweep logs."""

import json
import os
import re
import shutil
import subprocess
import sys
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import rundir, runloop
from jaxcrack.cli import main

RUN = ["--nx", "6", "--ny", "6", "--max-events", "2", "--solver", "lbfgs", "--quiet"]


def err_of(capsys, argv):
    rc = main(argv)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(
    "flags, want",
    [
        (["--seed", "18446744073709551616"], "seed must be an integer in [0, 2**63 - 1"),
        (["--seeds", "0:99999999999999999999"], "--seeds: seeds must be <= 2**63 - 1"),
        (["--seeds", "0:9223372036854775807"], "at most 1000000 are allowed"),
        (["--dp", "-1e-6"], "dp must be > 0, got -1e-06"),
        (["--K", "-1e4"], "K must be > 0"),
    ],
)
def test_bad_numbers_are_named(tmp_path, capsys, flags, want):
    rc, err = err_of(capsys, ["run", *RUN, *flags, "--out", str(tmp_path / "r")])
    assert rc == 2 and want in err, err
    assert not (tmp_path / "r").exists()


def test_random_gamma_seed_bounds():
    lat = jc.TriangularLattice(4, 4)
    for seed in (2**64, 2**63, -1):
        with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*63 - 1"):
            jc.random_gamma(seed, lat, 1e-3)
    assert jc.random_gamma(2**63 - 1, lat, 1e-3).shape == (lat.num_cells,)


def test_config_files_named(tmp_path, capsys):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("nx = 6 # größe\n".encode("latin-1"))
    rc, err = err_of(capsys, ["run", "--config", str(bad), "--out", str(tmp_path / "r")])
    assert rc == 2 and f"config file {bad} is not UTF-8" in err, err
    dup = tmp_path / "dup.toml"
    dup.write_text("max-events = 3\nmax_events = 5\n")
    rc, err = err_of(capsys, ["run", "--config", str(dup), "--out", str(tmp_path / "r")])
    assert rc == 2 and "'max-events' and 'max_events' name the same setting" in err, err
    sweep = tmp_path / "s.toml"
    sweep.write_bytes("[base]\nnx = 6 # größe\n".encode("latin-1"))
    rc, err = err_of(capsys, ["sweep", str(sweep), "--dry-run"])
    assert rc == 2 and f"sweep file {sweep} is not UTF-8" in err, err
    gtxt = tmp_path / "gamma.txt"
    gtxt.write_text("1.0 1.0 one\n")
    rc, err = err_of(capsys, ["run", *RUN, "--gamma-file", str(gtxt), "--out", str(tmp_path / "r")])
    assert rc == 2 and f"gamma_file {gtxt} cannot be read as text" in err, err


def test_api_inputs_named():
    for kw in (dict(K=True), dict(G=np.bool_(False)), dict(dgamma="0.001"), dict(dp=True)):
        a = dict(K=1e4, G=1e3, dgamma=1e-3) | kw
        with pytest.raises(ValueError, match=f"{next(iter(kw))} must be a number"):
            jc.Params(**a)
    lat = jc.TriangularLattice(4, 4)
    prm = jc.Params(1e4, 1e3, 1e-3)
    u = jnp.zeros((lat.num_vertices, 2))
    gamma = jc.random_gamma(0, lat, 1e-3)
    with pytest.raises(ValueError, match=r"phi must have shape \(24,\), got \(5,\)"):
        jc.energy(lat, u, jnp.zeros(5), 1.0, gamma, prm)
    with pytest.raises(ValueError, match=r"u must have shape"):
        jc.energy(lat, u[:-1], jnp.zeros(lat.num_cells), 1.0, gamma, prm)
    with pytest.warns(UserWarning, match="dp = 0.5 exceeds dgamma = 0.001"):
        jc.Params(1e4, 1e3, 1e-3, dp=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jc.Params(1e4, 1e3, 0.1, dp=0.02)


def test_gamma_outside_its_range_warns(tmp_path):
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = np.asarray(jc.random_gamma(0, lat, 1e-3)).copy()
    gamma[5] = 1e200
    with pytest.warns(RuntimeWarning, match=r"outside \[1 - dgamma, 1 \+ dgamma\]"):
        runloop.simulate_to_dir(tmp_path / "r", lat, gamma, prm, max_events=1)


def test_broken_pipe_is_quiet(tmp_path):
    lat = jc.TriangularLattice(6, 6)
    runloop.simulate_to_dir(
        tmp_path / "r", lat, jc.random_gamma(0, lat, 1e-3), jc.Params(1e4, 1e3, 1e-3), max_events=1
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_ENABLE_X64="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxcrack.cli", "info", str(tmp_path / "r")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    proc.stdout.close()  # the reader is gone before the first line (`| head -0`)
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert "BrokenPipeError" not in err and "Traceback" not in err, err
    assert proc.returncode == 141


def test_seeds_refuse_a_run_directory(tmp_path, capsys):
    lat = jc.TriangularLattice(6, 6)
    d = tmp_path / "D"
    runloop.simulate_to_dir(
        d, lat, jc.random_gamma(0, lat, 1e-3), jc.Params(1e4, 1e3, 1e-3), max_events=1
    )
    rc, err = err_of(capsys, ["run", *RUN, "--seeds", "0:2", "--out", str(d)])
    assert rc == 2 and "is a run directory" in err, err
    assert not list(d.glob("seed-*"))


def test_info_and_plot_verify_an_edited_run(tmp_path, capsys):
    lat = jc.TriangularLattice(6, 6)
    gamma = jc.random_gamma(0, lat, 1e-3)
    src = tmp_path / "src"
    runloop.simulate_to_dir(src, lat, gamma, jc.Params(1e4, 1e3, 1e-3), max_events=1)
    assert main(["info", str(src)]) == 0
    capsys.readouterr()
    edited = tmp_path / "edited"
    shutil.copytree(src, edited)
    m = json.loads((edited / "run.json").read_text())
    m["params"]["K"] = 2e4
    (edited / "run.json").write_text(json.dumps(m))
    rc, err = err_of(capsys, ["info", str(edited)])
    assert rc == 2 and "do not match the fingerprint" in err, err
    rc, err = err_of(capsys, ["plot", str(edited)])
    assert rc == 2 and "do not match the fingerprint" in err, err
    regamma = tmp_path / "gamma"
    shutil.copytree(src, regamma)
    np.save(regamma / "gamma.npy", np.asarray(gamma) * 1.0001)
    rc, err = err_of(capsys, ["info", str(regamma)])
    assert rc == 2 and "gamma.npy does not match the SHA-256" in err, err
    with pytest.raises(rundir.RunDirError, match="fingerprint"):
        jc.load_run(edited)


def test_sweep_serial_log_uses_the_points_dgamma(tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text(
        '[base]\nnx = 6\nny = 6\nsolver = "lbfgs"\nstop_depth = "none"\nseeds = "0:1"\n'
        "max_events = 3\nsnapshot_every = 1\ndgamma = 0.01\n[grid]\nK = [1e4]\n"
    )
    assert main(["sweep", str(spec), "--out", str(tmp_path / "sw"), "--serial"]) == 0
    out = capsys.readouterr().out
    rows = re.findall(r"p = ([0-9.]+), \(p-1\)/dgamma = (-?[0-9.]+)", out)
    assert rows, out
    for p, x in rows:
        assert float(x) == pytest.approx((float(p) - 1) / 0.01, abs=1e-3)


def test_sweep_size_and_nx_name_their_table(tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text("[base]\nsize = 6\nnx = 6\n[grid]\nK = [1e4]\n")
    rc, err = err_of(capsys, ["sweep", str(spec), "--dry-run"])
    assert rc == 2 and "[base]: give size or nx/ny, not both" in err, err
    spec.write_text("[base]\nny = 6\n[grid]\nsize = [6]\nnx = [8]\n")
    rc, err = err_of(capsys, ["sweep", str(spec), "--dry-run"])
    assert rc == 2 and "grid: give size or nx/ny, not both" in err, err


def test_huge_lattice_is_refused_with_the_estimate(tmp_path, capsys):
    from jaxcrack.lattice import check_run_memory, run_memory_estimate

    rc, err = err_of(
        capsys, ["run", "--nx", "100000000", "--ny", "8", "--out", str(tmp_path / "r")]
    )
    assert rc == 2 and re.search(r"needs about [0-9.]+ GiB of memory .* more than the", err), err
    assert not (tmp_path / "r").exists()
    with pytest.raises(ValueError, match=r"a 100 x 100 lattice \(19800 cells\) needs about"):
        check_run_memory(100, 100, limit=2**20)
    check_run_memory(100, 100, limit=2**40)
    assert run_memory_estimate(200, 8) < run_memory_estimate(400, 8)


def test_hardness_message_agrees_with_the_gamma_it_is_about(tmp_path):
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    with pytest.warns(RuntimeWarning, match="outside"):
        with pytest.raises(ValueError, match="below the hardness condition") as info:
            runloop.simulate_to_dir(tmp_path / "r", lat, np.full(lat.num_cells, 1e200), prm)
    need = float(re.search(r"Need K \+ G >= about ([0-9.e+]+[0-9])", str(info.value)).group(1))
    assert need > 1e4 + 1e3  # was "about 4.4955", below the K + G it refused
    assert not (tmp_path / "r").exists()


def test_relax_refuses_a_non_finite_or_negative_pressure():
    lat = jc.TriangularLattice(4, 4)
    prm = jc.Params(1e4, 1e3, 1e-3)
    u0, phi = np.zeros((lat.num_vertices, 2)), np.zeros(lat.num_cells)
    for p in (float("nan"), float("inf"), -0.1):
        with pytest.raises(ValueError, match="^p must"):
            jc.relax(lat, u0, phi, p, prm)


def test_simulate_warns_for_gamma_outside_its_range():
    lat = jc.TriangularLattice(4, 4)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = np.full(lat.num_cells, 1.0005)
    gamma[-1] = 1.5
    # The warning comes first; p_max below the onset then stops the run before it compiles.
    for run in (jc.simulate, jc.simulate_batch):
        g = gamma if run is jc.simulate else gamma[None]
        with (
            pytest.warns(RuntimeWarning, match="outside"),
            pytest.raises(ValueError, match="p_max"),
        ):
            run(lat, g, prm, p_max=0.5, progress=False)


@pytest.mark.parametrize(
    "kw, want",
    [
        (
            dict(lanes="processes"),
            "lanes must be one of ('vmap', 'threads', 'machine'), got 'processes'",
        ),
        (dict(lanes="threads", workers=0), "workers must be an integer >= 1, got 0"),
        (dict(lanes="threads", workers=True), "workers must be an integer >= 1, got True"),
        (dict(workers=2), "workers is for lanes='threads' only"),
        (dict(lanes="threads", shard=True), "use lanes='vmap'"),
        (dict(lanes="machine", shard=True), "use lanes='vmap'"),
        (dict(lanes="machine", workers=2), "workers is for lanes='threads' only"),
        (dict(lanes="machine", slots=0), "slots needs machine=True and an integer >= 1"),
        (dict(slots=2), "slots is for lanes='machine' only"),
    ],
)
def test_simulate_batch_lane_options_are_checked(kw, want):
    lat = jc.TriangularLattice(6, 6)
    gammas = np.stack([np.asarray(jc.random_gamma(s, lat, 1e-3)) for s in range(2)])
    with pytest.raises(ValueError, match=re.escape(want)):
        jc.simulate_batch(lat, gammas, jc.Params(1e4, 1e3, 1e-3), max_events=1, **kw)
