"""The reproduction scripts (scripts/reproduce, issue #6) at the hidden ``--scale smoke``."""

import importlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxcrack as jc

HERE = Path(__file__).resolve().parent
SCRIPTS = HERE.parent / "scripts" / "reproduce"
sys.path.insert(0, str(SCRIPTS))

FIGS = {
    "fig2_drying": ("lattice", "onset", "percolation", "run", "snapshots"),
    "fig3_KG_snapshots": ("panels", "g0_check"),
    "fig4_dgamma_snapshots": ("panels",),
    "fig5_delta_x": ("curves",),
    "fig6_alpha_vs_invG": ("points", "transition", "onset_check"),
    "fig7_alpha_vs_Gamma": ("points", "transition", "source"),
    "fig8_L_over_c": ("L", "c_mean", "L_over_c", "min_L_over_c", "argmin_L"),
}
COMMON_KEYS = ("figure", "scale", "wall_s", "machine")


def _mod(name):
    return importlib.import_module(name)


def _finite(x):
    return x is not None and isinstance(x, (int, float)) and math.isfinite(x)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """Every script once, in run_all's order, into one output folder (sharing the run cache)."""
    out = tmp_path_factory.mktemp("repro")
    run_all = _mod("run_all")
    data = {}
    for name in run_all.ORDER:
        data[name] = _mod(name).main(["--scale", "smoke", "--out", str(out), "--no-progress"])
    return out, data


@pytest.mark.parametrize("name", sorted(FIGS))
def test_writes_png_and_json(smoke, name):
    out, _ = smoke
    png = out / f"{name}.png"
    assert png.exists() and 1000 < png.stat().st_size < 300_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    d = json.loads((out / f"{name}.json").read_text())
    for key in FIGS[name] + COMMON_KEYS:
        assert key in d, key
    assert d["figure"] == name and d["scale"] == "smoke"
    assert _finite(d["wall_s"]) and d["wall_s"] >= 0
    assert d["machine"]["jax"] == __import__("jax").__version__


def test_fig8_L_over_c(smoke):
    out, _ = smoke
    d = json.loads((out / "fig8_L_over_c.json").read_text())
    n = d["lattice"][0]
    assert len(d["L"]) == len(d["c_mean"]) == 2 * (n - 1)
    ratio = np.array(d["L_over_c"], dtype=float)
    assert np.all(np.isfinite(ratio)) and np.all(ratio > 0)
    assert _finite(d["min_L_over_c"]) and d["min_L_over_c"] > 0
    assert d["min_L_over_c"] == pytest.approx(ratio.min())
    # c(L) of uniform gamma lies in [0, 2]; the inset path has the requested length.
    c = np.array(d["c_mean"])
    assert np.all((c >= 0) & (c <= 2))
    assert 1 <= len(d["inset_path"]) <= 2 * (n - 1)


def test_fig2_first_flip_at_analytic_onset(smoke):
    """eq. (air invasion condition): the first flip is on the first grid pressure past the
    analytic onset of this lattice's smallest surface gamma."""
    out, _ = smoke
    d = json.loads((out / "fig2_drying.json").read_text())
    on = d["onset"]
    assert 0.0 <= on["diff_in_dp"] < 1.0
    assert on["p_first_flip"] > 1.0 - d["dgamma"]  # shrinkage delays invasion beyond IP's onset
    assert _finite(d["percolation"]["ip_dry_fraction"])
    assert d["run"]["n_events"] > 0


def test_fig3_G0_is_invasion_percolation(smoke):
    out, _ = smoke
    d = json.loads((out / "fig3_KG_snapshots.json").read_text())
    assert len(d["panels"]) == 9
    for p in d["panels"]:
        assert p["n_events"] > 0 and _finite(p["Gamma"]) and p["Gamma"] > 0
        assert 0.0 <= p["nonconverged_fraction"] <= 1.0
    for row in d["g0_check"]:
        assert row["events"] > 0
        assert row["identical"] and row["identical_prefix"] == row["events"]
        assert row["avalanche_sets_equal"] == row["avalanches"] > 0
        assert row["all_drying"]


def test_fig6_fig7_share_the_sweep(smoke):
    out, data = smoke
    d6 = json.loads((out / "fig6_alpha_vs_invG.json").read_text())
    d7 = json.loads((out / "fig7_alpha_vs_Gamma.json").read_text())
    assert d7["source"].startswith("read from")
    assert [p["alpha_prime"] for p in d6["points"]] == [p["alpha_prime"] for p in d7["points"]]
    for p in d6["points"]:
        assert _finite(p["alpha_prime"]) and _finite(p["Gamma"])
        # a point's cost is that of its runs, also when they come from the store
        assert p["wall_s"] > 0 and p["events_total"] == round(p["events_mean"] * p["seeds"])
    again = _mod("fig6_alpha_vs_invG").main(
        ["--scale", "smoke", "--out", str(out), "--no-progress"]
    )
    assert [p["wall_s"] for p in again["points"]] == [p["wall_s"] for p in d6["points"]]
    oc = d6["onset_check"]
    assert oc["runs"] > 0 and 0.0 <= oc["max_abs_diff_in_dp"] < 1.0
    assert oc["first_cell_is_min_gamma_top_all"]
    d5 = json.loads((out / "fig5_delta_x.json").read_text())
    assert all(_finite(c["alpha_prime"]) for c in d5["curves"])


def test_fig7_recomputes_without_fig6_json(tmp_path):
    d = _mod("fig7_alpha_vs_Gamma").main(["--scale", "smoke", "--out", str(tmp_path)])
    assert d["source"].startswith("recomputed")
    assert (tmp_path / "fig7_alpha_vs_Gamma.png").exists()


def test_plain_ip_matches_the_test_suite_reference():
    """The script's heap IP and tests/test_invasion.py's frontier IP give the same order."""
    from test_invasion import plain_invasion_percolation as reference

    common = _mod("common")
    lat = jc.TriangularLattice(7, 9)
    gamma = np.asarray(jc.random_gamma(5, lat, 0.1))
    ours = common.plain_invasion_percolation(lat, gamma, 60)
    assert ours.tolist() == reference(lat, gamma, 60)
    assert common.plain_invasion_percolation(lat, gamma).size == lat.num_cells


def test_bad_scale_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as e:
        _mod("fig8_L_over_c").main(["--scale", "huge"])
    assert e.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def _fig2_rundir(out):
    return _mod("fig2_drying").main(
        ["--scale", "smoke", "--store", "rundir", "--out", str(out), "--no-progress"]
    )


def _events(out):
    """The events table of the one run of ``out/.runs``."""
    (d,) = (out / ".runs").iterdir()
    return jc.load_run(d).events


@pytest.fixture(scope="module")
def rundir_fig2(tmp_path_factory):
    out = tmp_path_factory.mktemp("rundir")
    return out, _fig2_rundir(out)


def test_rundir_store_packs_what_the_figure_needs(rundir_fig2, smoke):
    """--store rundir (the paper scale's): one pack per run, holding the manifest, gamma, the
    events, the newest checkpoint and exactly the snapshots the figure picks; the figure's
    numbers equal those of the pickle store."""
    import tarfile

    out, d = rundir_fig2
    (pack,) = (out / "runs").glob("*.tar.xz")
    with tarfile.open(pack) as tar:
        names = sorted(tar.getnames())
    snaps = [x for x in names if x.startswith("snapshots/")]
    picked = {s["event"] for s in d["snapshots"]}
    assert snaps == sorted(f"snapshots/snap-{k:09d}.npz" for k in picked)
    ckpts = [x for x in names if x.startswith("checkpoints/")]
    assert ckpts == [f"checkpoints/ckpt-{d['run']['n_events']:09d}.npz"]
    assert {"run.json", "gamma.npy", "events.csv"} <= set(names)
    ref = json.loads((smoke[0] / "fig2_drying.json").read_text())
    assert d["onset"] == ref["onset"] and d["percolation"] == ref["percolation"]
    assert d["snapshots"] == ref["snapshots"]
    assert d["run"]["n_events"] == ref["run"]["n_events"]


def test_rundir_store_finishes_from_the_pack_without_recomputing(
    rundir_fig2, tmp_path, monkeypatch
):
    """A fresh clone has only the committed packs: the figure is made from them, and nothing
    runs (a Runner would raise here)."""
    import shutil

    import jaxcrack.invasion

    out, d = rundir_fig2
    fresh = tmp_path / "clone"
    shutil.copytree(out / "runs", fresh / "runs")

    def no_runs(*a, **k):
        raise AssertionError("a finished run was recomputed")

    monkeypatch.setattr(jaxcrack.invasion, "Runner", no_runs)
    again = _fig2_rundir(fresh)
    assert again["run"]["cached"] and again["run"]["wall_s"] == d["run"]["wall_s"]
    for key in ("onset", "percolation", "snapshots"):
        assert again[key] == d[key]


def test_rundir_store_continues_an_interrupted_run_from_its_pack(
    rundir_fig2, tmp_path, monkeypatch
):
    """Stopped after 7 events (as SIGTERM does), packed, the run directory deleted: the next
    call unpacks the pack and continues to the same events as the uninterrupted run."""
    import shutil

    common = _mod("common")
    out, d = rundir_fig2
    monkeypatch.setattr(common, "STOP_AFTER_EVENTS", 7)
    with pytest.raises(common.Interrupted, match="after 7 events"):
        _fig2_rundir(tmp_path)
    (pack,) = (tmp_path / "runs").glob("*.tar.xz")
    assert common._pack_manifest(pack)["n_events"] == 7
    shutil.rmtree(tmp_path / ".runs")
    monkeypatch.setattr(common, "STOP_AFTER_EVENTS", None)
    again = _fig2_rundir(tmp_path)
    assert not again["run"]["cached"]
    (run,) = (tmp_path / ".runs").iterdir()
    sessions = json.loads((run / "run.json").read_text())["sessions"]
    assert [s["from_event"] for s in sessions] == [0, 7]
    a, b = _events(tmp_path), _events(out)
    for name in a._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    assert again["snapshots"] == d["snapshots"]


def test_rundir_store_resumes_with_tunables_and_more_checkpoints(
    rundir_fig2, tmp_path, monkeypatch
):
    """A run stopped after 7 events and continued with ``--tunable auto_switch=5
    --keep-checkpoints 3``: the new session records the tunable (the first none), the run
    keeps 3 checkpoints, and it makes the uninterrupted run's flips. Bad values stop before
    anything runs."""
    common = _mod("common")
    out, _ = rundir_fig2
    argv = ["--scale", "smoke", "--store", "rundir", "--out", str(tmp_path), "--no-progress"]
    for bad, msg in [
        (["--tunable", "bogus=1"], "--tunable: a tunable is written NAME=VALUE"),
        (["--keep-checkpoints", "1"], "--keep-checkpoints must be an integer >= 2"),
    ]:
        with pytest.raises(SystemExit, match=msg):
            _mod("fig2_drying").main(argv + bad)
    with pytest.raises(SystemExit, match="need --store rundir"):
        _mod("fig2_drying").main(["--scale", "smoke", "--tunable", "auto_switch=5"])
    monkeypatch.setattr(common, "STOP_AFTER_EVENTS", 7)
    with pytest.raises(common.Interrupted):
        _fig2_rundir(tmp_path)
    monkeypatch.setattr(common, "STOP_AFTER_EVENTS", None)
    _mod("fig2_drying").main(argv + ["--tunable", "auto_switch=5", "--keep-checkpoints", "3"])
    (run,) = (tmp_path / ".runs").iterdir()
    m = json.loads((run / "run.json").read_text())
    assert [s["tunables"] for s in m["sessions"]] == [{}, {"auto_switch": 5}]
    assert m["checkpointing"]["keep"] == 3 and len(list((run / "checkpoints").iterdir())) == 3
    a, b = _events(tmp_path), _events(out)
    np.testing.assert_array_equal(np.asarray(a.cell), np.asarray(b.cell))
    assert not np.array_equal(np.asarray(a.iterations), np.asarray(b.iterations))


def test_rundir_store_moves_the_stop_of_a_finished_run(rundir_fig2, tmp_path):
    """``--stop max_events=26`` on the finished 20-event smoke run: the run goes on from its
    last event to 26 under its key, the pack follows (a fresh folder holding only the pack
    loads 26 events), the JSON names the moved stop, the same command again computes nothing,
    and a stop the run has passed, or --stop without a run directory store, is refused."""
    import shutil

    out, d = rundir_fig2
    assert d["run"]["n_events"] == 20 and d["run"]["stop_reason"] == "max_events"
    shutil.copytree(out / "runs", tmp_path / "runs")
    argv = ["--scale", "smoke", "--store", "rundir", "--out", str(tmp_path), "--no-progress"]
    fig2 = _mod("fig2_drying")
    got = fig2.main(argv + ["--stop", "max_events=26"])
    assert got["run"]["n_events"] == 26 and got["run"]["stop_reason"] == "max_events"
    assert got["run"]["stops_moved"] == {"max_events": 26} and not got["run"]["cached"]
    a, b = _events(out), _events(tmp_path)
    for name in a._fields:  # the first 20 events are the finished run's
        np.testing.assert_array_equal(
            np.asarray(getattr(a, name)), np.asarray(getattr(b, name))[:20]
        )
    (run,) = (tmp_path / ".runs").iterdir()
    m = json.loads((run / "run.json").read_text())
    assert m["stops"] == {"max_events": 26} and len(m["sessions"]) == 2
    assert m["options"]["max_events"] == 20  # the run as it was started (its key)
    again = fig2.main(argv + ["--stop", "max_events=26"])
    assert again["run"]["cached"] and again["run"]["n_events"] == 26
    assert len(json.loads((run / "run.json").read_text())["sessions"]) == 2
    with pytest.raises(SystemExit, match="max_events must exceed the 26 events already run"):
        fig2.main(argv + ["--stop", "max_events=22"])
    fresh = tmp_path / "fresh"
    shutil.copytree(tmp_path / "runs", fresh / "runs")
    from_pack = fig2.main([*argv[:4], "--out", str(fresh), "--no-progress"])["run"]
    assert from_pack["n_events"] == 26 and from_pack["cached"]
    # A condition that did not end the run leaves a finished run as it is (nothing recorded);
    # run_all forwards --stop (and --tunable, --keep-checkpoints) to the scripts.
    same = fig2.main(argv + ["--stop", "stop_depth=0.99"])["run"]
    assert same["cached"] and same["stops_moved"] == {"max_events": 26}
    assert _mod("run_all").main(argv + ["--only", "fig2_drying", "--stop", "max_events=28"]) == 0
    m = json.loads((run / "run.json").read_text())
    assert m["n_events"] == 28 and m["stops"] == {"max_events": 28} and len(m["sessions"]) == 3
    # a moved condition the run has already met is refused when the run is reopened
    with pytest.raises(SystemExit, match=r"--stop: run .*stop_dry_fraction = 0.1 is already met"):
        fig2.main(argv + ["--stop", "max_events=30", "--stop", "stop_dry_fraction=0.1"])
    assert json.loads((run / "run.json").read_text())["n_events"] == 28
    for bad, msg in [
        (["--stop", "max_events=abc"], "--stop: max_events needs an integer or 'none'"),
        (["--stop", "max_events=30", "--draw-unfinished"], "cannot go with --stop"),
    ]:
        with pytest.raises(SystemExit, match=msg):
            fig2.main(argv + bad)
    with pytest.raises(SystemExit, match="--stop and --keep-checkpoints need --store rundir"):
        fig2.main(["--scale", "smoke", "--stop", "max_events=30"])


def test_rundir_store_moves_the_stop_of_an_unfinished_run_after_its_own(
    rundir_fig2, tmp_path, monkeypatch
):
    """A run stopped after 7 events and resumed with ``--stop max_events=24`` first finishes
    with its own stops (20 events, max_events), then goes on to 24: its first 20 events are the
    uninterrupted run's. A value out of range is refused before anything runs."""
    common = _mod("common")
    out, _ = rundir_fig2
    argv = ["--scale", "smoke", "--store", "rundir", "--out", str(tmp_path), "--no-progress"]
    with pytest.raises(SystemExit, match=r"--stop: stop_depth must lie in \(0.0, 1.0\]"):
        _mod("fig2_drying").main(argv + ["--stop", "stop_depth=5"])
    assert not (tmp_path / ".runs").exists() or not any((tmp_path / ".runs").iterdir())
    monkeypatch.setattr(common, "STOP_AFTER_EVENTS", 7)
    with pytest.raises(common.Interrupted):
        _fig2_rundir(tmp_path)
    monkeypatch.setattr(common, "STOP_AFTER_EVENTS", None)
    got = _mod("fig2_drying").main(argv + ["--stop", "max_events=24"])["run"]
    assert got["n_events"] == 24 and got["stops_moved"] == {"max_events": 24}
    (run,) = (tmp_path / ".runs").iterdir()
    m = json.loads((run / "run.json").read_text())
    assert [s["from_event"] for s in m["sessions"]] == [0, 7, 20]
    a, b = _events(out), _events(tmp_path)
    np.testing.assert_array_equal(np.asarray(a.cell), np.asarray(b.cell)[:20])


def test_draw_unfinished_draws_a_stopped_run_without_computing(tmp_path, monkeypatch):
    """--draw-unfinished makes the figure from what the store holds: a run stopped after 7
    events is drawn with those 7 events, nothing runs (a Runner would raise), the pack is left
    as it was, and the JSON lists the run as unfinished."""
    import jaxcrack.invasion

    common = _mod("common")
    monkeypatch.setattr(common, "STOP_AFTER_EVENTS", 7)
    with pytest.raises(common.Interrupted):
        _fig2_rundir(tmp_path)
    monkeypatch.setattr(common, "STOP_AFTER_EVENTS", None)
    (pack,) = (tmp_path / "runs").glob("*.tar.xz")
    before = pack.read_bytes()

    def no_runs(*a, **k):
        raise AssertionError("--draw-unfinished computed a run")

    monkeypatch.setattr(jaxcrack.invasion, "Runner", no_runs)
    argv = ["--scale", "smoke", "--store", "rundir", "--out", str(tmp_path), "--no-progress"]
    d = _mod("fig2_drying").main(argv + ["--draw-unfinished"])
    assert d["run"]["n_events"] == 7 and d["run"]["stop_reason"] == "interrupted"
    js = json.loads((tmp_path / "fig2_drying.json").read_text())
    assert js["unfinished_runs"] == {
        pack.name.split(".")[0]: {"events": 7, "stop_reason": "interrupted"}
    }
    assert pack.read_bytes() == before
    for bad in (["--draw-unfinished", "--no-cache"], ["--draw-unfinished", "--store", "pickle"]):
        with pytest.raises(SystemExit, match="draw-unfinished"):
            _mod("fig2_drying").main(["--scale", "smoke", "--out", str(tmp_path)] + bad)


def test_script_main_ends_a_stopped_run_with_status_130(capsys):
    common = _mod("common")

    def stopped():
        raise common.Interrupted("run abc stopped after 7 events; packed into x.tar.xz")

    with pytest.raises(SystemExit) as exc:
        common.script_main(stopped)
    assert exc.value.code == 130
    err = capsys.readouterr().err
    assert "after 7 events" in err and "run the same command again" in err
    assert "Traceback" not in err


def test_rundir_store_runs_a_grid_on_dask_workers(tmp_path):
    """With --workers > 1 the runs of a grid are computed first on a dask LocalCluster (Figs.
    5-7): one pack per run, and each run equals the same run made in this process. (lbfgs,
    whose programs the persistent compilation cache keeps, so the workers compile little.)"""
    import argparse

    common = _mod("common")
    args = argparse.Namespace(
        out=tmp_path, scale="smoke", store="rundir", no_cache=False, progress=False, workers=2
    )
    specs = [
        dict(
            n=6, K=1e4, G=G, dgamma=1e-2, seed=0, snapshot_every=None, max_events=6, solver="lbfgs"
        )
        for G in (1e2, 1e3)
    ]
    common._prefetch(args, [(spec, None) for spec in specs])
    assert len(list((tmp_path / "runs").glob("*.tar.xz"))) == 2
    assert not (tmp_path / ".runs" / "STOP").exists()
    for spec in specs:
        res = common._run_dir(args, spec, None)
        assert res.cached and res.n_events == 6
        lat = jc.TriangularLattice(6, 6)
        ref = jc.simulate(
            lat,
            jc.random_gamma(0, lat, 1e-2),
            jc.Params(1e4, spec["G"], 1e-2),
            max_events=6,
            solver="lbfgs",
        )
        # Flips, not evaluation counts: the workers run XLA on one thread, this process may not.
        for name in ("cell", "p_index", "converged"):
            np.testing.assert_array_equal(getattr(res.events, name), getattr(ref.events, name))


def test_workers_must_be_a_positive_integer():
    with pytest.raises(SystemExit, match="--workers must be an integer >= 1"):
        _mod("fig8_L_over_c").main(["--scale", "smoke", "--workers", "0"])


def test_no_cache_recomputes_a_shared_run_once_per_process(tmp_path, monkeypatch):
    """run_all passes --no-cache to every script; a run that two figures share is recomputed
    once, not once per figure."""
    common = _mod("common")
    monkeypatch.setattr(common, "_FRESH", set())
    argv = ["--scale", "smoke", "--store", "rundir", "--out", str(tmp_path)]
    fig2 = _mod("fig2_drying")
    assert not fig2.main(argv)["run"]["cached"]
    assert fig2.main(argv)["run"]["cached"]  # stored: without --no-cache it is loaded
    first, second = fig2.main(argv + ["--no-cache"]), fig2.main(argv + ["--no-cache"])
    assert not first["run"]["cached"] and second["run"]["cached"]
    assert first["run"]["n_events"] == second["run"]["n_events"]


def test_the_stop_flag_file_stops_worker_runs_only(tmp_path):
    """The flag file that stops prefetch workers keeps a queued run from starting; a stale one
    (its process killed) does not stop the runs of a later call in the main process."""
    common = _mod("common")
    stop = tmp_path / ".runs" / "STOP"
    stop.parent.mkdir(parents=True)
    stop.touch()
    spec = dict(n=6, K=1e4, G=1e3, dgamma=1e-2, seed=0, snapshot_every=None, max_events=3)
    assert common._prefetch_task(str(tmp_path), "smoke", spec) == "interrupted"
    assert not (tmp_path / "runs").exists()
    d = _fig2_rundir(tmp_path)
    assert d["run"]["n_events"] > 0 and d["run"]["stop_reason"] != "interrupted"


def test_paper_status_tables_the_packs(rundir_fig2, capsys):
    out, d = rundir_fig2
    assert _mod("paper_status").main(["--out", str(out)]) == 0
    text = capsys.readouterr().out
    (pack,) = (out / "runs").glob("*.tar.xz")
    (row,) = [line for line in text.splitlines() if line.startswith(f"| {pack.name[:16]} ")]
    assert "| 6x6 |" in row and "| finished |" in row and f"| {d['run']['n_events']} |" in row
    assert "1 runs" in text
