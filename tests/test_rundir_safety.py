"""Run directories under concurrent use and damage (issue 14): the lock is taken before any
check, resume validates its cadence as run does, malformed manifests are refused naming the
file and the field, leftover temporary files are removed."""

import json
import os
import subprocess
import sys
import time

import pytest

import jaxcrack as jc
from jaxcrack import rundir, runloop
from jaxcrack.cli import main

RUN = ["--nx", "6", "--ny", "6", "--seed", "3", "--max-events", "2", "--solver", "lbfgs"]
# The in-process runs use the same solver: plain L-BFGS is cached across processes (the default
# "auto" calls SciPy from the step and compiles afresh in every process, see test_resume.py).
SOLVER = "lbfgs"


def cli_env(tmp_path_factory, **extra):
    # The session's compilation cache (tests/conftest.py), shared with the other CLI tests.
    cache = os.environ.get(
        "JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "jax_cache")
    )
    env = dict(
        os.environ,
        MPLBACKEND="Agg",
        JAX_PLATFORMS="cpu",
        JAX_ENABLE_X64="1",
        JAX_COMPILATION_CACHE_DIR=cache,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )
    env.pop("_JAXCRACK_CRASH_TEST", None)
    env.pop("_JAXCRACK_SLOW_START", None)
    env.update(extra)
    return env


def jaxcrack(*args):
    return [sys.executable, "-m", "jaxcrack.cli", *args]


def test_concurrent_start_is_refused_and_the_first_run_survives(tmp_path, tmp_path_factory):
    out = tmp_path / "D"
    lat = jc.TriangularLattice(8, 8)
    gamma = jc.random_gamma(0, lat, 1e-3)  # computed before the window below opens
    # The first run sleeps this long holding the lock, before it writes anything; the window
    # only has to cover the two refused calls and the listing below (milliseconds).
    first = subprocess.Popen(
        jaxcrack("run", *RUN, "--quiet", "--out", str(out)),
        env=cli_env(tmp_path_factory, _JAXCRACK_SLOW_START="6"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # Wait until the first process holds the lock (it writes its pid into .lock).
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            lock = out / ".lock"
            if lock.is_file() and lock.read_text().strip() == str(first.pid):
                break
            assert first.poll() is None, first.communicate()
            time.sleep(0.2)
        else:
            pytest.fail("the first run never took the lock")
        # A second run during the first one's start: refused before it writes anything.
        with pytest.raises(rundir.RunDirError, match="in use by another jaxcrack process"):
            runloop.simulate_to_dir(out, lat, gamma, jc.Params(1e4, 1e3, 1e-3), max_events=3)
        with pytest.raises(rundir.RunDirError, match="in use by another jaxcrack process"):
            runloop.simulate_to_dir(out, lat, gamma, jc.Params(1e4, 1e3, 1e-3), overwrite=True)
        assert sorted(p.name for p in out.iterdir()) == [".lock"]
        _, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, err
    m = json.loads((out / "run.json").read_text())
    assert m["lattice"] == {"nx": 6, "ny": 6} and m["status"] == "finished"
    # After the first run finished: the same run is "already held", another one refused.
    proc = subprocess.run(
        jaxcrack("run", *RUN, "--quiet", "--out", str(out)),
        env=cli_env(tmp_path_factory),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2 and "already holds this run" in proc.stderr, proc.stderr
    with pytest.raises(rundir.RunDirError, match="different parameters"):
        runloop.simulate_to_dir(out, lat, gamma, jc.Params(1e4, 1e3, 1e-3), max_events=3)
    s = rundir.run_summary(out)
    assert s["manifest"]["lattice"] == {"nx": 6, "ny": 6}
    assert s["checkpoints"] and all(c["valid"] for c in s["checkpoints"])


def test_invalid_input_after_the_lock_leaves_no_directory(tmp_path):
    lat = jc.TriangularLattice(6, 6)
    gamma = jc.random_gamma(0, jc.TriangularLattice(4, 4), 1e-3)  # wrong shape
    with pytest.raises(ValueError, match="gamma"):
        runloop.simulate_to_dir(tmp_path / "x", lat, gamma, jc.Params(1e4, 1e3, 1e-3))
    assert not (tmp_path / "x").exists()


def test_leftover_temporary_files_are_removed_by_a_new_run(tmp_path):
    out = tmp_path / "D"
    out.mkdir()
    (out / ".gamma.npy.tmp-99999").write_bytes(b"half")  # a kill before run.json existed
    lat = jc.TriangularLattice(6, 6)
    runloop.simulate_to_dir(
        out,
        lat,
        jc.random_gamma(0, lat, 1e-3),
        jc.Params(1e4, 1e3, 1e-3),
        max_events=1,
        solver=SOLVER,
    )
    assert not [p.name for p in out.rglob("*.tmp-*")]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    lat = jc.TriangularLattice(6, 6)
    return lat, jc.random_gamma(1, lat, 1e-3), jc.Params(1e4, 1e3, 1e-3)


@pytest.fixture(scope="module")
def interrupted(small, tmp_path_factory):
    path = tmp_path_factory.mktemp("int") / "run"
    lat, gamma, prm = small
    out = runloop.simulate_to_dir(
        path, lat, gamma, prm, max_events=3, should_stop=lambda: True, solver=SOLVER
    )
    assert out.status == "interrupted"
    return path


@pytest.mark.parametrize(
    "flags",
    [
        ["--checkpoint-every", "0"],
        ["--checkpoint-seconds", "0"],
        ["--checkpoint-every", "0", "--checkpoint-seconds", "0"],
        ["--checkpoint-every", "-3"],
    ],
)
def test_resume_validates_its_cadence_as_run_does(interrupted, flags, capsys):
    before = (interrupted / "run.json").read_bytes()
    assert main(["resume", str(interrupted), "--quiet", *flags]) == 2
    err = capsys.readouterr().err
    assert "must be an integer >= 1" in err or "checkpoint_seconds must be > 0" in err
    assert (interrupted / "run.json").read_bytes() == before
    with pytest.raises(ValueError, match="checkpoint_"):
        runloop.resume_dir(interrupted, checkpoint_every=0, checkpoint_seconds=0)
    # run refuses the same values
    assert main(["run", *RUN, "--quiet", "--out", str(interrupted.parent / "x"), *flags]) == 2
    assert not (interrupted.parent / "x").exists()


def _edit(m, how):
    if how == "list":
        return [1, 2, 3]
    if how == "null":
        return None
    if how == "no params":
        del m["params"]
    elif how == "nx eight":
        m["lattice"]["nx"] = "eight"
    elif how == "versions null":
        m["versions"] = None
    elif how == "n_events many":
        m["n_events"] = "many"
    elif how == "K string":
        m["params"]["K"] = "1e4"
    elif how == "status":
        m["status"] = "done"
    return m


WANT = {
    "list": "a JSON array, not an object",
    "null": "a JSON null, not an object",
    "no params": "field 'params' is missing",
    "nx eight": "field 'lattice.nx' must be an integer >= 1, got \"eight\"",
    "versions null": "field 'versions' must be an object, got null",
    "n_events many": "field 'n_events' must be an integer >= 0, got \"many\"",
    "K string": "field 'params.K' must be a finite number",
    "status": "field 'status' must be one of",
}


@pytest.mark.parametrize("how", list(WANT))
def test_malformed_manifest_is_refused_naming_file_and_field(interrupted, tmp_path, how, capsys):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(interrupted, d)
    m = json.loads((d / "run.json").read_text())
    (d / "run.json").write_text(json.dumps(_edit(m, how)))
    for cmd in ("info", "plot", "resume"):
        assert main([cmd, str(d), "--quiet"] if cmd == "resume" else [cmd, str(d)]) == 2, cmd
        err = capsys.readouterr().err
        assert str(d / "run.json") in err and WANT[how] in err, (cmd, err)
    with pytest.raises(rundir.RunDirError, match="run.json"):
        jc.load_run(d)


def test_full_disk_names_the_file_and_marks_the_run_failed(small, tmp_path, monkeypatch):
    import errno

    lat, gamma, prm = small
    out = tmp_path / "D"
    real = runloop.write_snapshot
    calls = []

    def full(path, manifest, snap):
        calls.append(snap.event)
        if len(calls) > 2:
            f = path / "snapshots" / f"snap-{snap.event:09d}.npz"
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(f))
        return real(path, manifest, snap)

    monkeypatch.setattr(runloop, "write_snapshot", full)
    with pytest.raises(runloop.RunFailed, match=r"No space left on device: '.*snap-0+3\.npz'"):
        runloop.simulate_to_dir(out, lat, gamma, prm, max_events=6, snapshot_every=1, solver=SOLVER)
    m = json.loads((out / "run.json").read_text())
    assert m["status"] == "failed" and "No space left" in m["error"]
    assert not list(out.rglob("*.tmp-*"))
    monkeypatch.setattr(runloop, "write_snapshot", real)
    done = runloop.resume_dir(out)  # space again: the run continues
    assert done.status == "finished" and done.result.n_events == 6


def test_atomic_write_names_the_file_and_leaves_no_temporary(tmp_path):
    from jaxcrack import files

    with pytest.raises(OSError, match=str(tmp_path / "missing" / "y.bin")):
        files.atomic_write(tmp_path / "missing" / "y.bin", b"data")
    assert not list(tmp_path.rglob("*.tmp-*"))


def test_read_only_directory_is_refused_before_the_start(small, tmp_path, monkeypatch):
    lat, gamma, prm = small
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.geteuid() == 0:
        # root writes into read-only folders: emulate what any other user gets from the OS.
        import builtins

        from jaxcrack import files

        def denied(file, *a, **k):
            if str(file).startswith(str(ro)):
                raise PermissionError(13, "Permission denied", str(file))
            return builtins.open(file, *a, **k)

        monkeypatch.setattr(files, "open", denied, raising=False)
    try:
        t0 = time.monotonic()
        with pytest.raises(rundir.RunDirError, match="cannot write to .*choose a writable"):
            runloop.simulate_to_dir(ro, lat, gamma, prm, max_events=2)
        assert time.monotonic() - t0 < 5
        assert not (ro / "run.json").exists()
    finally:
        ro.chmod(0o755)
