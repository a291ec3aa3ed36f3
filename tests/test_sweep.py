"""Ensembles and parameter sweeps (issue 6): spec validation (exit 2 naming the parameter),
canonical hashing, `run --seeds`, a sweep on a 2-worker dask LocalCluster whose driver is
killed (SIGKILL) after the first completion marker and then rerun, `--point-index`, markers
that do not verify, and `summarize`.

The sweep subprocesses share a persistent JAX compilation cache and use the plain L-BFGS solver
(see tests/test_resume.py for why), so only the first process of the module compiles.
"""

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxcrack import cli, rundir
from jaxcrack import sweep as sw

SPEC = """\
# 4 points x 1 seed; the grid axes are taken in sorted order (K, then max_events), so the
# short points 0 and 2 alternate with the long points 1 and 3.
[base]
nx = 6
ny = 6
solver = "lbfgs"
stop_depth = "none"
seeds = "0:1"
checkpoint_every = 4

[grid]
K = [1e4, 2e4]
max_events = [3, 40]
"""


def cli_env(tmp_path_factory):
    env = dict(
        os.environ,
        MPLBACKEND="Agg",
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=os.environ.get(
            "JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "jax_cache")
        ),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )
    env.pop("_JAXCRACK_CRASH_TEST", None)
    return env


def jaxcrack(*args):
    return [sys.executable, "-m", "jaxcrack.cli", *args]


def tree_state(folder: Path) -> dict:
    """{relative path: (mtime_ns, sha256)} of every file below ``folder``."""
    out = {}
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            out[str(f.relative_to(folder))] = (
                f.stat().st_mtime_ns,
                hashlib.sha256(f.read_bytes()).hexdigest(),
            )
    return out


def markers(sweep_dir: Path) -> list[Path]:
    return sorted((sweep_dir / "points").glob("*/complete.json"))


# ------------------------------------------------------------------ spec validation: exit 2


def grid(**axes):
    return {"base": {"nx": 6, "ny": 6}, "grid": axes}


@pytest.mark.parametrize(
    "raw, message",
    [
        (grid(foo=[1]), "unknown key 'foo' in [grid]"),
        ({"bogus": {}}, "unknown table or key 'bogus'"),
        ({"base": {"K": 1e4}}, "needs a [grid] table or [[points]]"),
        (grid(K=[]), "[grid] K is an empty list"),
        (grid(K=1e4), "[grid] K must be a list"),
        (grid(K=[-1.0]), "K must be > 0"),
        (grid(G=[-2.0]), "G must be >= 0"),
        (grid(dgamma=[1.5]), "dgamma must lie in (0.0, 1.0)"),
        (grid(nu=[1.0]), "nu must lie in"),
        (grid(nx=[2]), "nx must be an integer >= 3"),
        (grid(K=["big"]), "K must be a float"),
        (grid(stop_depth=[2.0]), "stop_depth"),
        (grid(max_events=[0]), "max_events must be an integer >= 1"),
        (grid(solver=["cg"]), "solver must be one of"),
        (grid(K=[1.0], G=[0.5]), "hardness condition"),
        (grid(seeds=["8:0"]), "range '8:0' is empty"),
        (grid(seeds=["a:b"]), "seeds[0] must be an int >= 0"),
        (grid(seeds=[[1, 1]]), "seed 1 appears twice"),
        (grid(checkpoint_every=[3]), "the checkpoint cadence goes into [base]"),
        ({"base": {"checkpoint_every": 0}, "grid": {"K": [1e4]}}, "checkpoint_every"),
        ({"points": [{"K": 1e4}, {"K": 10000}]}, "is the same point as point 0"),
        ({"points": [{"size": 8, "nx": 6}]}, "give size or nx/ny, not both"),
        ({"sweep": {"x0_max": -1}, "points": [{}]}, "x0_max must be a number > 0"),
    ],
)
def test_invalid_specs_name_the_parameter(raw, message):
    with pytest.raises(sw.SpecError) as e:
        sw.spec_from_dict(raw, source="s.toml")
    assert message in str(e.value), str(e.value)


def test_invalid_input_exits_2_before_anything_starts(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[base]\nnx = 6\nny = 6\n[grid]\nK = [1e4, -5.0]\n")
    out = tmp_path / "never"
    assert cli.main(["sweep", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxcrack sweep: error:") and "K must be > 0" in err, err
    assert "point 1" in err  # which point of the grid
    assert not out.exists()
    good = tmp_path / "good.toml"
    good.write_text(SPEC)
    assert cli.main(["sweep", str(good), "--out", str(out), "--point-index", "4"]) == 2
    assert "point-index 4 is out of range" in capsys.readouterr().err
    assert cli.main(["sweep", str(good), "--out", str(out), "--workers", "0"]) == 2
    assert "workers must be" in capsys.readouterr().err
    assert not out.exists()
    assert cli.main(["run", "--seeds", "8:0", "--out", str(out), "-q"]) == 2
    assert "--seeds range '8:0' is empty" in capsys.readouterr().err
    assert cli.main(["run", "--seeds", "0:2", "--seed", "1", "--out", str(out), "-q"]) == 2
    assert "not both" in capsys.readouterr().err
    assert not out.exists()


# -------------------------------------------------------------------------------- hashing


def test_hash_is_canonical_stable_and_order_independent():
    a = sw.spec_from_dict(
        {
            "base": {"nx": 6, "ny": 6, "solver": "lbfgs", "stop_depth": "none", "seeds": "0:2"},
            "grid": {"K": [1e4, 2e4], "G": [1e3]},
        }
    )
    # the same sweep: other key order, other spelling of the numbers, explicit defaults,
    # seeds as a list in another order, another checkpoint cadence
    b = sw.spec_from_dict(
        {
            "grid": {"G": [1000], "K": [10000, 20000.0]},
            "base": {
                "seeds": [1, 0],
                "stop-depth": "none",
                "solver": "lbfgs",
                "ny": 6,
                "nx": 6,
                "dp": 1e-3 / 500,
                "b": 1e4,
                "checkpoint_every": 7,
            },
        }
    )
    assert [p.hash for p in a.points] == [p.hash for p in b.points]
    assert [p.params for p in a.points] == [p.params for p in b.points]
    assert [p.params["K"] for p in a.points] == [1e4, 2e4]
    assert a.points[0].params["dp"] == 2e-6 and a.points[0].params["seeds"] == [0, 1]
    assert b.cadence["checkpoint_every"] == 7 and a.cadence["checkpoint_every"] == 50
    # stable across processes and releases: pinned value (changes only with the defaults of
    # `jaxcrack run` or the canonical form, which must then be a deliberate change)
    text = sw.canonical_json(a.points[0].params)
    assert '"K":10000.0' in text and ", " not in text
    assert a.points[0].hash == hashlib.sha256(text.encode()).hexdigest()[:16]
    assert a.points[0].hash == PINNED_HASH, a.points[0].hash
    c = sw.spec_from_dict({"base": {"nx": 6, "ny": 6}, "points": [{"K": 10000.000000001}]})
    d = sw.spec_from_dict({"base": {"nx": 6, "ny": 6}, "points": [{"K": 10000.0}]})
    assert c.points[0].hash != d.points[0].hash


PINNED_HASH = "f1384252857f292a"


def test_parse_seeds():
    assert sw.parse_seeds("0:8") == list(range(8))
    assert sw.parse_seeds("2:10:4") == [2, 6]
    assert sw.parse_seeds("3,1") == [1, 3]
    assert sw.parse_seeds(5) == [5]
    for bad in ("8:0", "-2:3", "1:2:0", "x", [], True, 1.5, [0, -1]):
        with pytest.raises(sw.SpecError):
            sw.parse_seeds(bad)


# -------------------------------------------------------------------------- run --seeds

RUN = ["--nx", "6", "--ny", "6", "--stop-depth", "none", "--max-events", "3"]
RUN += ["--solver", "lbfgs", "--quiet"]


def test_run_seeds_writes_one_directory_per_seed_equal_to_single_runs(tmp_path):
    ens = tmp_path / "ens"
    assert cli.main(["run", *RUN, "--seeds", "0:2", "--out", str(ens)]) == 0
    assert sorted(p.name for p in ens.iterdir()) == ["seed-0", "seed-1"]
    for s in (0, 1):
        single = tmp_path / f"single-{s}"
        assert cli.main(["run", *RUN, "--seed", str(s), "--out", str(single)]) == 0
        a, b = ens / f"seed-{s}", single
        assert (a / "events.csv").read_bytes() == (b / "events.csv").read_bytes()
        assert (a / "gamma.npy").read_bytes() == (b / "gamma.npy").read_bytes()
        ma, mb = rundir.read_manifest(a), rundir.read_manifest(b)
        assert ma["fingerprint"] == mb["fingerprint"] and ma["status"] == "finished"
        assert ma["gamma"]["source"]["seed"] == s
    assert (ens / "seed-0/gamma.npy").read_bytes() != (ens / "seed-1/gamma.npy").read_bytes()
    # rerunning the command skips the finished seeds without touching them ...
    before = tree_state(ens)
    assert cli.main(["run", *RUN, "--seeds", "0:2", "--out", str(ens)]) == 0
    assert tree_state(ens) == before
    # ... extends the ensemble, and refuses other parameters
    assert cli.main(["run", *RUN, "--seeds", "0:3", "--out", str(ens)]) == 0
    assert rundir.read_manifest(ens / "seed-2")["status"] == "finished"
    assert cli.main(["run", *RUN, "--K", "2e4", "--seeds", "0:2", "--out", str(ens)]) == 2


# ------------------------------------------------- the sweep: kill the driver, rerun, compare


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("spec") / "tiny.toml"
    f.write_text(SPEC)
    return f


@pytest.fixture(scope="module")
def killed_and_rerun(spec_file, tmp_path_factory):
    """Sweep on a 2-worker LocalCluster, SIGKILL the driver once the first marker exists,
    rerun. Returns (sweep dir, files of the points complete at the kill, the seed directories
    left unfinished by the kill, stdout of the rerun)."""
    env = cli_env(tmp_path_factory)
    # The driver and its dask workers are killed together (a new session, killpg), as a crash
    # would take them; a worker that outlived the driver could still finish the run that was
    # meant to stay partial. The kill comes once a point is complete and another seed is
    # running; if that seed still finished in between (tiny runs take milliseconds), the
    # attempt is repeated in a fresh directory.
    for _attempt in range(3):
        out = tmp_path_factory.mktemp("killed") / "sweep"
        cmd = jaxcrack("sweep", str(spec_file), "--out", str(out), "--workers", "2", "-q")
        proc = subprocess.Popen(
            cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
        )
        t0 = time.monotonic()
        while proc.poll() is None and not (markers(out) and _running_runs(out)):
            if time.monotonic() - t0 > 400:
                os.killpg(proc.pid, signal.SIGKILL)
                pytest.fail("the sweep completed no point")
            time.sleep(0.005)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        rc = proc.wait(timeout=60)
        err = proc.stderr.read().decode()
        proc.stderr.close()
        assert rc == -signal.SIGKILL, (rc, err)
        done = markers(out)
        assert 1 <= len(done) < 4, done  # killed midway
        kept = {m.parent.name: tree_state(m.parent) for m in done}
        # wait until no process holds a run directory
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and _locked(out):
            time.sleep(0.2)
        partial = [
            d for d in _unmarked_runs(out) if rundir.read_manifest(d)["status"] != "finished"
        ]
        if partial:
            break
    assert partial  # a run killed midway
    rerun = subprocess.run(cmd[:-1], env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    return out, kept, partial, rerun.stdout


def _unmarked_runs(sweep_dir):
    """Seed directories with a run.json in points that have no marker."""
    return [
        d
        for d in sweep_dir.glob("points/*/seed-*")
        if (d / "run.json").is_file() and not (d.parent / "complete.json").exists()
    ]


def _running_runs(sweep_dir):
    """Unmarked seed directories whose run.json says the run is still going."""
    out = []
    for d in _unmarked_runs(sweep_dir):
        try:
            if rundir.read_manifest(d)["status"] == "running":
                out.append(d)
        except (OSError, ValueError):  # being written
            continue
    return out


def _locked(sweep_dir):
    import fcntl

    for f in sweep_dir.glob("points/*/seed-*/.lock"):
        with open(f, "a+") as fh:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                return True
    return False


@pytest.fixture(scope="module")
def clean(spec_file, tmp_path_factory, killed_and_rerun):
    # In this process (the killed sweep and its rerun above ran as commands): no further start of
    # a Python with jax, and plain L-BFGS's compiled step is in the persistent cache.
    out = tmp_path_factory.mktemp("clean") / "sweep"
    assert cli.main(["sweep", str(spec_file), "--out", str(out), "--serial", "-q"]) == 0
    return out


def test_rerun_skips_complete_points_and_equals_a_clean_sweep(killed_and_rerun, clean):
    out, kept, partial, stdout = killed_and_rerun
    # the points complete before the kill were not recomputed: every file untouched
    for h, files in kept.items():
        assert tree_state(out / "points" / h) == files, h
    assert f"{len(kept)} skipped as already complete" in stdout
    # the runs killed midway were resumed (a second session in their run directories)
    for d in partial:
        assert len(rundir.read_manifest(d)["sessions"]) >= 2, d
    # every point is complete and equal to the clean sweep: same directories, same events
    # (events.csv byte for byte: nothing appended twice), same final states
    assert len(markers(out)) == len(markers(clean)) == 4
    assert sorted(p.name for p in (out / "points").iterdir()) == sorted(
        p.name for p in (clean / "points").iterdir()
    )
    for pdir in (out / "points").iterdir():
        other = clean / "points" / pdir.name
        assert (pdir / "point.json").read_bytes() == (other / "point.json").read_bytes()
        for rd in pdir.glob("seed-*"):
            rc = other / rd.name
            assert (rd / "events.csv").read_bytes() == (rc / "events.csv").read_bytes(), rd
            a = rundir.latest_checkpoint(rd)[2]
            b = rundir.latest_checkpoint(rc)[2]
            for k in a:
                if k not in ("run_id", "fingerprint", "wall_time_s", "checksum"):
                    assert np.array_equal(a[k], b[k]), (rd, k)
            ma, mb = rundir.read_manifest(rd), rundir.read_manifest(rc)
            for k in ("params", "options", "lattice", "fingerprint", "n_events", "stop_reason"):
                assert ma[k] == mb[k], k
            assert ma["status"] == "finished"
    listing = json.loads((out / "sweep.json").read_text())
    assert [p["index"] for p in listing["points"]] == [0, 1, 2, 3]


def test_marker_contents_and_invalid_markers_are_redone(clean, spec_file):
    spec = sw.load_spec(spec_file)
    p = spec.points[0]
    pdir = sw.point_dir(clean, p)
    body = json.loads((pdir / "complete.json").read_text())
    files = body["seeds"]["0"]["files"]
    assert {"run.json", "events.csv", "gamma.npy"} <= set(files)
    assert any(k.startswith("checkpoints/") for k in files)
    assert sw.marker_state(pdir, p) == ("complete", None)
    # a marker damaged or edited by hand is never accepted ...
    good = (pdir / "complete.json").read_bytes()
    (pdir / "complete.json").write_bytes(good[:-20])
    assert sw.marker_state(pdir, p)[0] == "invalid"
    (pdir / "complete.json").write_bytes(good.replace(b'"n_events": 3', b'"n_events": 4'))
    assert sw.marker_state(pdir, p) == ("invalid", "the marker fails its own SHA-256")
    # ... the point is redone: its files verify, so no run is touched, the marker is rewritten
    run_files = tree_state(pdir / "seed-0")
    assert cli.main(["sweep", str(spec_file), "--out", str(clean), "--point-index", "0"]) == 0
    assert sw.marker_state(pdir, p) == ("complete", None)
    assert tree_state(pdir / "seed-0") == run_files
    # an output changed after completion (a line appended to events.csv, as a second append
    # would do) invalidates the marker; redoing the point resumes it and restores the file
    ev = pdir / "seed-0" / "events.csv"
    want = ev.read_bytes()
    ev.write_bytes(want + want.splitlines(keepends=True)[-1])
    assert sw.marker_state(pdir, p) == ("invalid", "seed 0: events.csv fails its SHA-256")
    assert not sw.verify_seed_dir(pdir / "seed-0", p.params, 0)[0]
    assert cli.main(["sweep", str(spec_file), "--out", str(clean), "--point-index", "0"]) == 0
    assert ev.read_bytes() == want
    assert sw.marker_state(pdir, p) == ("complete", None)


def test_point_index_runs_one_point_in_process(killed_and_rerun, spec_file, tmp_path, capsys):
    out = killed_and_rerun[0]
    job = tmp_path / "job"
    assert cli.main(["sweep", str(spec_file), "--out", str(job), "--point-index", "2"]) == 0
    spec = sw.load_spec(spec_file)
    assert [m.parent.name for m in markers(job)] == [spec.points[2].hash]
    a = sw.point_dir(job, spec.points[2]) / "seed-0" / "events.csv"
    assert a.read_bytes() == (sw.point_dir(out, spec.points[2]) / "seed-0/events.csv").read_bytes()
    before = tree_state(job)
    assert cli.main(["sweep", str(spec_file), "--out", str(job), "--point-index", "2"]) == 0
    assert "complete; skipped" in capsys.readouterr().out
    assert tree_state(job) == before
    assert cli.main(["sweep", str(spec_file), "--out", str(job), "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"4 points -> {job}"
    assert "complete" in lines[3] and all("pending" in lines[k] for k in (1, 2, 4))


def test_summarize_writes_every_column_and_both_figures(killed_and_rerun, tmp_path):
    out = killed_and_rerun[0]
    assert cli.main(["summarize", str(out), "--out", str(tmp_path), "-q"]) == 0
    with open(tmp_path / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == sw.SUMMARY_COLUMNS
    assert [r["index"] for r in rows] == ["0", "1", "2", "3"]
    assert {r["status"] for r in rows} == {"complete"}
    assert [int(r["events"]) for r in rows] == [3, 40, 3, 40]
    for r in rows:
        assert all(r[c] != "" for c in ("Gamma", "p_onset", "p_first_flip", "run_time_s"))
        assert float(r["p_first_flip"]) >= float(r["p_onset"]) - 1e-9
        assert 0 < float(r["dry_fraction"]) < 1 and r["seeds"] == "0"
    long = [r for r in rows if r["max_events"] == "40"]
    assert all(np.isfinite(float(r["alpha_prime"])) for r in long)
    assert all(int(r["alpha_prime_points"]) >= 2 for r in long)
    for name in ("alpha_vs_inverse_G", "alpha_vs_Gamma"):
        png = tmp_path / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1024
        assert (tmp_path / "figures" / f"{name}.pdf").is_file()


def test_scheduler_attaches_to_a_running_cluster(killed_and_rerun, tmp_path, tmp_path_factory):
    from distributed import LocalCluster

    out = killed_and_rerun[0]
    one = tmp_path / "one.toml"  # point 0 of SPEC, written another way: the same hash
    one.write_text(
        '[base]\nnx = 6\nny = 6\nsolver = "lbfgs"\nstop_depth = "none"\ncheckpoint_every = 4\n'
        "[[points]]\nK = 10000\nmax_events = 3\nseeds = [0]\n"
    )
    env = {**sw.worker_env(), **{k: v for k, v in cli_env(tmp_path_factory).items() if "JAX" in k}}
    res = tmp_path / "res"
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None, env=env
    ) as cluster:
        addr = cluster.scheduler_address
        assert cli.main(["sweep", str(one), "--out", str(res), "--scheduler", addr, "-q"]) == 0
        assert len(cluster.workers) == 1  # the sweep used the cluster and left it running
    (m,) = markers(res)
    theirs = out / "points" / m.parent.name / "seed-0" / "events.csv"
    assert (m.parent / "seed-0" / "events.csv").read_bytes() == theirs.read_bytes()


def test_help_of_sweep_and_summarize(capsys):
    for cmd, flags in (
        ("sweep", ("--scheduler", "--workers", "--point-index", "--serial", "--dry-run")),
        ("summarize", ("--x0-max", "--formats")),
        ("run", ("--seeds",)),
    ):
        with pytest.raises(SystemExit) as e:
            cli.main([cmd, "--help"])
        assert e.value.code == 0
        text = capsys.readouterr().out
        assert f"usage: jaxcrack {cmd}" in text
        assert all(f in text for f in flags), cmd
