"""The `jaxcrack` command line: smoke tests through the installed entry point (run with a TOML
config, info, plot, resume, demo, SIGINT/SIGTERM) and exit codes in-process (2 for invalid
input naming the parameter, 1 for a failed run naming the event)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import checkpoints, cli, rundir

SCRIPT = shutil.which("jaxcrack", path=os.path.dirname(sys.executable))
BASE = [sys.executable, "-m", "jaxcrack.cli"] if SCRIPT is None else [SCRIPT]


def env_for(tmp_path_factory):
    return dict(
        os.environ,
        MPLBACKEND="Agg",
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=os.environ.get(
            "JAX_COMPILATION_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "jax_cache")
        ),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )


def sh(tmp_path_factory, *args, timeout=600):
    return subprocess.run(
        [*BASE, *args],
        env=env_for(tmp_path_factory),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def png_ok(path: Path):
    assert path.is_file(), path
    assert path.stat().st_size > 1024 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path


# --------------------------------------------------------------------------------- help


def test_help_of_every_command(capsys, tmp_path_factory):
    proc = sh(tmp_path_factory, "--help", timeout=120)
    assert proc.returncode == 0 and "Exit codes" in proc.stdout
    for cmd in ("run", "resume", "plot", "info", "demo"):
        assert cmd in proc.stdout
        with pytest.raises(SystemExit) as e:
            cli.main([cmd, "--help"])
        assert e.value.code == 0
        text = capsys.readouterr().out
        assert f"usage: jaxcrack {cmd}" in text
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    text = capsys.readouterr().out
    for flag in ("--K", "--G", "--dgamma", "--nu", "--b", "--dp", "--seed", "--gamma-file"):
        assert flag in text
    for flag in ("--stop-depth", "--solver", "--gtol", "--snapshot-every", "--config", "--out"):
        assert flag in text
    assert "--checkpoint-every" in text and "--checkpoint-seconds" in text


# ------------------------------------------------------------------- invalid input: exit 2


@pytest.mark.parametrize(
    "args, name",
    [
        (["--K", "-1"], "K must be > 0"),
        (["--G", "-2"], "G must be >= 0"),
        (["--nx", "2"], "nx"),
        (["--dgamma", "1.5"], "dgamma must lie in (0.0, 1.0)"),
        (["--nu", "1"], "nu"),
        (["--dp", "0"], "dp must be > 0"),
        (["--seed", "-1"], "seed"),
        (["--stop-depth", "2"], "stop_depth"),
        (["--max-events", "0"], "max_events"),
        (["--solver", "cg"], "solver"),
        (["--gtol", "-1"], "gtol"),
        (["--snapshot-every", "0"], "snapshot_every"),
        (["--checkpoint-every", "0"], "checkpoint_every"),
        (["--checkpoint-seconds", "0"], "checkpoint_seconds"),
        (["--K", "1", "--G", "0.5"], "hardness condition"),
        (["--gamma-file", "missing.npy"], "gamma_file"),
        (["--p-max", "0.5"], "p_max"),
        (["--tunable", "bogus=1"], "crawl_lowrank"),  # names the valid tunables
        (["--tunable", "crawl_patience"], "NAME=VALUE"),
        (["--tunable", "crawl_patience=abc"], "tunable crawl_patience needs a value of type int"),
        (["--tunable", "crawl_patience=0"], "crawl_patience must be an integer >= 1"),
    ],
)
def test_invalid_run_options_exit_2_naming_the_parameter(args, name, tmp_path, capsys):
    out = tmp_path / "never"
    assert cli.main(["run", "--nx", "5", "--ny", "5", *args, "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxcrack run: error:") and name in err, err
    assert not out.exists()


def test_bad_values_and_config_files_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["run", "--K", "abc"])
    assert e.value.code == 2 and "--K" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main(["run", "--on-nonconvergence", "ignore"])
    assert e.value.code == 2 and "--on-nonconvergence" in capsys.readouterr().err
    cases = {
        "foo = 1\n": "unknown key 'foo'",
        "K = 'big'\n": "K must be a float",
        "nx = 6.5\n": "nx must be an int",
        "start = 'middle'\n": "start must be one of onset, zero",
        "K = \n": "not valid TOML",
    }
    for text, msg in cases.items():
        f = tmp_path / "c.toml"
        f.write_text(text)
        assert cli.main(["run", "--config", str(f), "--out", str(tmp_path / "n")]) == 2
        assert msg in capsys.readouterr().err
    assert cli.main(["run", "--config", str(tmp_path / "none.toml")]) == 2
    assert "cannot be read" in capsys.readouterr().err
    for cmd in ("info", "plot", "resume"):
        assert cli.main([cmd, str(tmp_path)]) == 2
        assert "not a jaxcrack run directory" in capsys.readouterr().err


# ------------------------------------------------------------- run / info / plot / resume


@pytest.fixture(scope="module")
def config_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    conf = d / "case.toml"
    conf.write_text(
        "nx = 6\nny = 6\nK = 1e4\nG = 1000\ndgamma = 1e-3\nseed = 2\n"
        "stop-depth = 'none'\nmax_events = 9\nsnapshot_every = 2\ncheckpoint_every = 2\n"
        "solver = 'lbfgs'\n"  # cacheable across processes (see test_resume.py)
    )
    out = d / "run"
    t0 = time.perf_counter()
    proc = sh(
        tmp_path_factory, "run", "--config", str(conf), "--max-events", "5", "--out", str(out)
    )
    return out, proc, time.perf_counter() - t0


def test_run_with_config_file_and_override(config_run):
    out, proc, _ = config_run
    assert proc.returncode == 0, proc.stderr
    assert "snapshot after event 2" in proc.stdout and "snapshot after event 4" in proc.stdout
    assert "finished: 5 events" in proc.stdout and "analytic onset p_c" in proc.stdout
    assert "\r" not in proc.stderr  # no progress bar when stderr is not a terminal
    m = rundir.read_manifest(out)
    assert m["options"]["max_events"] == 5 and m["options"]["stop_depth"] is None
    assert m["lattice"] == {"nx": 6, "ny": 6} and m["gamma"]["source"]["seed"] == 2
    assert m["versions"]["x64"] is True and m["status"] == "finished"
    res = jc.load_run(out)
    assert res.n_events == 5 and res.stop_reason == "max_events"
    assert [s.event for s in res.snapshots] == [2, 4, 5]


def test_info(config_run, tmp_path_factory):
    out, _, _ = config_run
    proc = sh(tmp_path_factory, "info", str(out), timeout=120)
    assert proc.returncode == 0, proc.stderr
    for text in (
        "status         finished",
        "K = 10000",
        "x64 True",
        "jax 0.",
        "5 events",
        "tunables       the package defaults (last session)",
    ):
        assert text in proc.stdout, proc.stdout
    proc = sh(tmp_path_factory, "info", str(out), "--json", timeout=120)
    s = json.loads(proc.stdout)
    assert s["state"]["n_events"] == 5 and s["checkpoints"][0]["valid"]


def test_plot_with_frames_and_movie(config_run, tmp_path_factory):
    out, _, _ = config_run
    proc = sh(tmp_path_factory, "plot", str(out), "--frames", "--movie", "--formats", "png")
    assert proc.returncode == 0, proc.stderr
    fig = out / "figures"
    for name in ("snapshot", "snapshots", "drying_curves", "delta_x"):
        png_ok(fig / f"{name}.png")
    frames = sorted((fig / "frames").glob("frame-*.png"))
    assert len(frames) == 3
    for f in frames:
        png_ok(f)
    gif = (fig / "snapshots.gif").read_bytes()
    assert gif[:6] == b"GIF89a" and len(gif) > 2048


def test_resume_finished_and_with_different_parameters(config_run, tmp_path_factory, capsys):
    out, _, _ = config_run
    proc = sh(tmp_path_factory, "resume", str(out), timeout=120)
    assert proc.returncode == 0 and "already finished" in proc.stdout
    assert cli.main(["resume", str(out), "--K", "2e4"]) == 2
    assert "K: 10000.0 in the run directory, 20000.0 given" in capsys.readouterr().err
    assert cli.main(["resume", str(out), "--seed", "5"]) == 2
    assert "seed: 2 in the run directory, 5 given" in capsys.readouterr().err
    assert cli.main(["resume", str(out), "--tunable", "current_memory=0"]) == 2
    assert "current_memory must be an integer >= 1" in capsys.readouterr().err
    assert cli.main(["resume", str(out), "--keep-checkpoints", "1"]) == 2
    assert "keep_checkpoints must be an integer >= 2" in capsys.readouterr().err
    assert cli.main(["run", "--nx", "6", "--ny", "6", "--G", "0", "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "different parameters" in err and "G: 1000.0 in the run directory, 0.0 given" in err


def test_resume_with_a_later_stop_goes_on(config_run, tmp_path, capsys):
    out, _, _ = config_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    before = jc.load_run(run)
    for args, msg in [
        (["--stop", "bogus=1"], "NAME one of stop_depth, stop_dry_fraction, max_events"),
        (["--stop", "max_events"], "NAME=VALUE"),
        (["--stop", "max_events=abc"], "max_events needs an integer or 'none'"),
        (["--stop", "max_events=5"], "max_events must exceed the 5 events already run"),
        (["--stop", "stop_depth=2"], r"stop_depth must lie in (0.0, 1.0]"),
    ]:
        assert cli.main(["resume", str(run), "-q", *args]) == 2
        assert msg in capsys.readouterr().err
    assert jc.load_run(run).n_events == 5  # refused before anything was written
    assert cli.main(["resume", str(run), "-q", "--stop", "max-events=7"]) == 0
    res = jc.load_run(run)
    assert res.n_events == 7 and res.stop_reason == "max_events"
    assert np.array_equal(res.events.cell[:5], before.events.cell)
    m = rundir.read_manifest(run)
    assert m["options"]["max_events"] == 5 and m["stops"] == {"max_events": 7}
    capsys.readouterr()
    assert cli.main(["info", str(run)]) == 0
    text = capsys.readouterr().out
    assert "max_events = 7" in text and "stops moved    max_events = 7" in text


# ------------------------------------------------------------------------- signals


def _wait_lines(path, n, proc, limit=300):
    t0 = time.monotonic()
    while proc.poll() is None and time.monotonic() - t0 < limit:
        try:
            if (path / "events.csv").read_bytes().count(b"\n") - 1 >= n:
                return
        except OSError:
            pass
        time.sleep(0.001)


def test_sigterm_and_sigint_stop_at_an_event_boundary_with_a_checkpoint(tmp_path, tmp_path_factory):
    out = tmp_path / "run"
    args = ["--nx", "6", "--ny", "6", "--seed", "3", "--stop-depth", "none", "--max-events", "40"]
    args += ["--snapshot-every", "4", "--checkpoint-every", "1000", "--checkpoint-seconds", "1e4"]
    args += ["--solver", "lbfgs"]
    env = env_for(tmp_path_factory)
    for k, sig in enumerate((signal.SIGTERM, signal.SIGINT)):
        cmd = [*BASE, "run", *args, "--out", str(out)] if k == 0 else [*BASE, "resume", str(out)]
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        _wait_lines(out, 3 + 10 * k, proc)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 128 + sig, stderr.decode()
        assert f"interrupted by {signal.Signals(sig).name}" in stderr.decode()
        assert "jaxcrack resume" in stderr.decode()
        m = rundir.read_manifest(out)
        assert m["status"] == "interrupted"
        n_csv = (out / "events.csv").read_bytes().count(b"\n") - 1
        assert m["n_events"] == n_csv < 40  # the checkpoint holds every event logged
        assert checkpoints.list_checkpoints(out)[-1][0] == n_csv
        assert jc.load_run(out).stop_reason == "interrupted"
    proc = subprocess.run([*BASE, "resume", str(out)], env=env, capture_output=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    res = jc.load_run(out)  # (bitwise equality with an uninterrupted run: test_resume.py)
    assert res.n_events == 40 and res.stop_reason == "max_events"
    assert (out / "events.csv").read_bytes().count(b"\n") == 41
    assert [s["from_event"] for s in rundir.read_manifest(out)["sessions"]][0] == 0


# ------------------------------------------------------------------ failure and demo


def test_failed_run_exits_1_naming_the_event(tmp_path, capsys):
    out = tmp_path / "fail"
    args = ["run", "--nx", "6", "--ny", "6", "--max-events", "2", "--maxiter", "5"]
    code = cli.main([*args, "--on-nonconvergence", "raise", "--out", str(out), "-q"])
    assert code == 1
    err = capsys.readouterr().err
    assert "run failed at event 0" in err and "did not converge" in err
    assert rundir.read_manifest(out)["status"] == "failed"


def test_demo(tmp_path, tmp_path_factory, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--nx", "6", "--ny", "6", "--max-events", "4", "--out", str(out)]
    proc = sh(tmp_path_factory, *args, "--solver", "lbfgs", "--formats", "png,pdf", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "analytic onset" in proc.stdout and "figures" in proc.stdout
    for name in ("snapshot", "snapshots", "drying_curves", "delta_x"):
        png_ok(out / "figures" / f"{name}.png")
        assert (out / "figures" / f"{name}.pdf").read_bytes()[:4] == b"%PDF"
    assert jc.load_run(out).n_events == 4
    assert rundir.read_manifest(out)["label"] == "demo"
    # running the demo again replaces its own directory, never another run's (the solver of
    # the first run: its compiled step comes from the persistent cache)
    assert cli.main([*args, "--solver", "lbfgs", "--formats", "png", "-q"]) == 0
    other = tmp_path / "other"
    shutil.copytree(out, other)
    m = json.loads((other / "run.json").read_text())
    m["label"] = None
    (other / "run.json").write_text(json.dumps(m))
    assert cli.main(["demo", "--out", str(other), "-q"]) == 2
    assert "did not write" in capsys.readouterr().err
