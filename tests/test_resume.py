"""Kill-and-resume: SIGKILL a running `jaxcrack run` at several moments (three of them inside a
checkpoint write), resume each time, and compare with the uninterrupted run bit for bit.

The subprocesses share a persistent JAX compilation cache, so each restart costs about 3 s
instead of a fresh compile (the cached executable is the one a fresh compile gives). The run
uses the plain L-BFGS solver because executables with host callbacks (the default solver's
sparse Newton polish) are never cached; the checkpoint and resume code is the same for every
solver.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import checkpoints, rundir

# Plain L-BFGS: its compiled step has no host callback, so the persistent cache can hold it
# (the default "auto" solver calls SciPy from the step and compiles afresh in every process).
RUN = [
    "--nx", "6", "--ny", "6", "--seed", "3", "--stop-depth", "none", "--max-events", "30",
    "--snapshot-every", "4", "--checkpoint-every", "2", "--solver", "lbfgs", "--quiet",
]  # fmt: skip


def cli_env(tmp_path_factory, **extra):
    cache = os.environ.get(
        "JAX_COMPILATION_CACHE_DIR", tmp_path_factory.getbasetemp() / "jax_cache"
    )
    env = dict(
        os.environ,
        MPLBACKEND="Agg",
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=str(cache),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )
    env.pop("_JAXCRACK_CRASH_TEST", None)
    env.update(extra)
    return env


def jaxcrack(*args):
    return [sys.executable, "-m", "jaxcrack.cli", *args]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "run"
    proc = subprocess.run(
        jaxcrack("run", *RUN, "--out", str(path)),
        env=cli_env(tmp_path_factory),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    return path


def n_lines(path):
    try:
        with open(path, "rb") as fh:
            return fh.read().count(b"\n") - 1
    except OSError:
        return -1


def test_sigkill_at_random_moments_then_resume_gives_the_same_run(reference, tmp_path_factory):
    rng = np.random.default_rng(20130528)
    path = tmp_path_factory.mktemp("killed") / "run"
    env = cli_env(tmp_path_factory)
    # (how to kill, argument): inside the k-th checkpoint write of that process (half the temp
    # file written / temp complete but not renamed / renamed but run.json not updated), or
    # from outside after a random number of events plus a random delay.
    plan = [
        ("write", 3),
        ("rename", 2),
        ("after", 2),
        ("random", int(rng.integers(3, 12))),
        ("random", int(rng.integers(12, 24))),
    ]
    killed = 0
    for k, (how, arg) in enumerate(plan):
        cmd = jaxcrack("run", *RUN, "--out", str(path)) if k == 0 else jaxcrack("resume", str(path))
        if how == "random":
            cmd.append("--quiet")
            proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            t0 = time.monotonic()
            while proc.poll() is None and n_lines(path / "events.csv") < arg:
                if time.monotonic() - t0 > 300:
                    proc.kill()
                    pytest.fail("run made no progress")
                time.sleep(0.001)
            time.sleep(float(rng.uniform(0, 0.02)))
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
            rc = proc.wait(timeout=60)
            proc.stderr.close()
        else:
            e = dict(env, _JAXCRACK_CRASH_TEST=f"{how}:{arg}")
            rc = subprocess.run(cmd, env=e, capture_output=True, timeout=600).returncode
        assert rc in (-signal.SIGKILL, 0), (how, arg, rc)
        killed += rc == -signal.SIGKILL
        if how == "write":
            # the torn temporary file is there, the renamed checkpoints are intact
            tmp = list((path / "checkpoints").glob(".ckpt-*.tmp-*"))
            assert tmp, list((path / "checkpoints").iterdir())
            for _, f in checkpoints.list_checkpoints(path):
                checkpoints.read_checkpoint(f)
    assert killed >= 3  # the injected kills always land; random ones may come too late
    proc = subprocess.run(
        jaxcrack("resume", str(path)), env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    assert not list(path.rglob(".*.tmp-*"))  # stale temporary files were removed

    a, b = jc.load_run(reference), jc.load_run(path)
    assert a.n_events == b.n_events == 30 and a.stop_reason == b.stop_reason == "max_events"
    assert np.array_equal(a.events.cell, b.events.cell)
    assert np.array_equal(a.events.p_index, b.events.p_index)
    assert np.array_equal(a.events.dry, b.events.dry)
    assert a.events.margin.tobytes() == b.events.margin.tobytes()  # to the last bit
    for name in a.events._fields:
        assert np.array_equal(getattr(a.events, name), getattr(b.events, name)), name
    for name in a.observables._fields:
        assert np.array_equal(getattr(a.observables, name), getattr(b.observables, name)), name
    assert a.u.tobytes() == b.u.tobytes() and np.array_equal(a.phi, b.phi)
    assert [s.event for s in a.snapshots] == [s.event for s in b.snapshots]
    for s, t in zip(a.snapshots, b.snapshots, strict=True):
        assert s.u.tobytes() == t.u.tobytes() and np.array_equal(s.phi, t.phi)
    # the human-readable log was truncated and rewritten: byte-identical
    assert (reference / "events.csv").read_bytes() == (path / "events.csv").read_bytes()
    m = rundir.read_manifest(path)
    assert m["status"] == "finished" and len(m["sessions"]) == len(plan) + 1
