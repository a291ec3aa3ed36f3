"""Run directories (jaxcrack.rundir, jaxcrack.runloop): load_run round trips, files readable
with NumPy and the standard library, in-process interrupt and resume, corrupted checkpoints,
refusals."""

import csv
import hashlib
import io
import json

import numpy as np
import pytest

import jaxcrack as jc
from jaxcrack import checkpoints, files, rundir, runloop

OPTS = dict(max_events=8, snapshot_every=3)


@pytest.fixture(scope="module")
def case():
    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-3)
    gamma = jc.random_gamma(4, lat, 1e-3)
    ref = jc.simulate(lat, gamma, prm, progress=False, **OPTS)
    return lat, prm, gamma, ref


def assert_same_result(a, b):
    """Exactly the same run: every event column, observables, final state and snapshots."""
    assert a.n_events == b.n_events
    for name in a.events._fields:
        x, y = getattr(a.events, name), getattr(b.events, name)
        assert x.dtype == y.dtype, name
        assert np.array_equal(x, y), name
    for name in a.observables._fields:
        assert np.array_equal(getattr(a.observables, name), getattr(b.observables, name)), name
    assert np.array_equal(a.phi, b.phi) and np.array_equal(a.u, b.u)
    assert a.p == b.p and a.p_index == b.p_index and a.onset_index == b.onset_index
    assert a.stop_reason == b.stop_reason
    assert [s.event for s in a.snapshots] == [s.event for s in b.snapshots]
    for s, t in zip(a.snapshots, b.snapshots, strict=True):
        assert s.p == t.p and s.p_index == t.p_index
        assert np.array_equal(s.u, t.u) and np.array_equal(s.phi, t.phi)
    assert np.array_equal(a.gamma, b.gamma)
    assert (a.lattice.nx, a.lattice.ny) == (b.lattice.nx, b.lattice.ny)
    for k in ("K", "G", "dgamma", "nu", "b", "dp"):
        assert float(getattr(a.params, k)) == float(getattr(b.params, k)), k
    assert a.solver == b.solver and a.gtol == b.gtol


def run_dir(path, case, **kw):
    lat, prm, gamma, _ = case
    return runloop.simulate_to_dir(path, lat, gamma, prm, gamma_source={"seed": 4}, **OPTS, **kw)


@pytest.fixture(scope="module")
def finished(case, tmp_path_factory):
    path = tmp_path_factory.mktemp("io") / "run"
    out = run_dir(path, case, checkpoint_every=2)
    return path, out


def test_simulate_to_dir_and_load_run_equal_simulate(case, finished):
    path, out = finished
    ref = case[3]
    assert out.status == "finished" and out.error is None
    assert_same_result(out.result, ref)
    loaded = jc.load_run(path)
    assert_same_result(loaded, ref)
    assert loaded.versions["x64"] is True and loaded.versions["jax"] == ref.versions["jax"]
    assert [c[0] for c in checkpoints.list_checkpoints(path)] == [6, 8]  # the newest two are kept


def test_files_are_readable_without_jaxcrack(case, finished):
    path, _ = finished
    ref = case[3]
    m = json.loads((path / "run.json").read_text())
    assert m["format"] == "jaxcrack-run" and m["status"] == "finished"
    assert m["lattice"] == {"nx": 6, "ny": 6} and m["params"]["K"] == 1e4
    assert m["versions"]["x64"] is True and {"jax", "jaxlib", "jaxcrack"} <= set(m["versions"])
    assert m["options"]["max_events"] == 8 and m["stop_reason"] == "max_events"
    gamma_bytes = (path / "gamma.npy").read_bytes()
    assert hashlib.sha256(gamma_bytes).hexdigest() == m["gamma"]["sha256"]
    assert np.array_equal(np.load(path / "gamma.npy"), np.asarray(case[2]))

    ckpt = path / m["latest_checkpoint"]
    z = np.load(ckpt)  # no pickles anywhere
    h = hashlib.sha256()  # the checksum recipe of the README
    for k in sorted(set(z.files) - {"checksum"}):
        a = np.ascontiguousarray(z[k])
        for part in (k.encode(), a.dtype.str.encode(), repr(a.shape).encode(), a.tobytes()):
            h.update(part)
    assert h.hexdigest() == str(z["checksum"])
    assert int(z["n_events"]) == 8
    assert np.array_equal(z["event_cell"], ref.events.cell)
    assert np.array_equal(z["event_margin"], ref.events.margin)
    assert np.array_equal(z["event_p"], ref.events.p)
    assert np.array_equal(z["event_X_max"], ref.observables.X_max)
    assert np.array_equal(z["u"], ref.u) and np.array_equal(z["phi"], ref.phi)
    assert z["snapshot_events"].tolist() == [3, 6]

    snap = np.load(path / "snapshots" / "snap-000000003.npz")
    assert int(snap["event"]) == 3 and snap["u"].shape == (36, 2) and snap["phi"].shape == (60,)
    assert sorted(p.name for p in (path / "snapshots").iterdir()) == [
        "snap-000000003.npz",
        "snap-000000006.npz",
        "snap-000000008.npz",  # the final state
    ]
    with open(path / "events.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 8
    assert [int(r["cell"]) for r in rows] == ref.events.cell.tolist()
    assert [float(r["margin"]) for r in rows] == ref.events.margin.tolist()  # repr round-trips
    assert {"p", "(p-1)/dgamma", "X_0", "X_1", "converged"} <= set(rows[0])


def test_interrupt_then_resume_in_process(case, tmp_path):
    path = tmp_path / "run"
    calls = {"n": 0}
    seen = []

    def stop():
        calls["n"] += 1
        return calls["n"] > 5  # five steps, then stop at the event boundary

    cb = runloop.Callbacks(on_event=lambda ev, runner: seen.append(ev.index))
    out = run_dir(path, case, checkpoint_every=100, should_stop=stop, callbacks=cb)
    assert out.status == "interrupted" and seen == [0, 1, 2, 3, 4]
    part = jc.load_run(path)
    assert part.stop_reason == "interrupted" and part.n_events == 5
    assert np.array_equal(part.events.cell, case[3].events.cell[:5])
    assert json.loads((path / "run.json").read_text())["status"] == "interrupted"
    msgs = []
    res = runloop.resume_dir(path, callbacks=runloop.Callbacks(on_message=msgs.append))
    assert res.status == "finished" and res.resumed_from == 5
    assert any("resuming from" in m for m in msgs)
    assert_same_result(res.result, case[3])
    assert_same_result(jc.load_run(path), case[3])
    m = json.loads((path / "run.json").read_text())
    assert [s["from_event"] for s in m["sessions"]] == [0, 5]


def _interrupted_with_two_checkpoints(case, path):
    n = {"k": 0}

    def stop():
        n["k"] += 1
        return n["k"] > 5

    run_dir(path, case, checkpoint_every=2, should_stop=stop)
    return [k for k, _ in checkpoints.list_checkpoints(path)]


@pytest.mark.parametrize("damage", ["truncate", "bad_checksum"])
def test_corrupt_newest_checkpoint_is_detected_and_the_previous_used(case, tmp_path, damage):
    path = tmp_path / "run"
    assert _interrupted_with_two_checkpoints(case, path) == [4, 5]
    newest = path / "checkpoints" / "ckpt-000000005.npz"
    if damage == "truncate":
        data = newest.read_bytes()
        newest.write_bytes(data[: len(data) // 3])
    else:  # a valid zip whose arrays no longer match the stored SHA-256
        with np.load(newest) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["event_margin"][-1] = np.nextafter(arrays["event_margin"][-1], np.inf)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        newest.write_bytes(buf.getvalue())
    with pytest.raises(rundir.CheckpointError, match="checksum|cannot be read"):
        checkpoints.read_checkpoint(newest)
    info = rundir.run_summary(path)
    assert [(c["n_events"], c["valid"]) for c in info["checkpoints"]] == [(5, False), (4, True)]
    assert info["state"]["n_events"] == 4
    assert jc.load_run(path).n_events == 4
    msgs = []
    res = runloop.resume_dir(path, callbacks=runloop.Callbacks(on_message=msgs.append))
    assert res.resumed_from == 4 and any("ckpt-000000005.npz" in m for m in msgs)
    assert (path / "checkpoints" / "ckpt-000000005.npz.corrupt").exists()
    assert_same_result(res.result, case[3])


def test_refusals(case, finished, tmp_path):
    import shutil

    lat, prm, gamma, _ = case
    src, _ = finished
    with pytest.raises(rundir.RunDirError, match="K: 10000.0 in the run directory, 20000.0 given"):
        runloop.resume_dir(src, expect={"K": 2e4})
    with pytest.raises(rundir.RunDirError, match="nx: 6 in the run directory, 8 given"):
        runloop.resume_dir(src, expect={"nx": 8})
    # the same directory with other parameters or another lattice: refused, named
    with pytest.raises(rundir.RunDirError, match="different parameters.*G: 1000.0"):
        runloop.simulate_to_dir(src, lat, gamma, jc.Params(1e4, 2e3, 1e-3), **OPTS)
    lat8 = jc.TriangularLattice(8, 6)
    with pytest.raises(rundir.RunDirError, match="nx: 6 in the run directory, 8 given"):
        runloop.simulate_to_dir(src, lat8, jc.random_gamma(0, lat8, 1e-3), prm, **OPTS)
    with pytest.raises(rundir.RunDirError, match="already holds this run"):
        runloop.simulate_to_dir(src, lat, gamma, prm, gamma_source={"seed": 4}, **OPTS)

    def copy(name, edit):
        dst = tmp_path / name
        shutil.copytree(src, dst)
        m = json.loads((dst / "run.json").read_text())
        m["status"] = "interrupted"
        edit(m, dst)
        (dst / "run.json").write_text(json.dumps(m))
        return dst

    edited = copy("edited", lambda m, d: m["params"].update(K=2e4))
    with pytest.raises(rundir.RunDirError, match="fingerprint"):
        runloop.resume_dir(edited)
    major = copy("major", lambda m, d: m["versions"].update(jaxcrack="7.0.0"))
    with pytest.raises(rundir.RunDirError, match="jaxcrack 7.0.0.*different major version"):
        runloop.resume_dir(major)
    regamma = copy("gamma", lambda m, d: np.save(d / "gamma.npy", np.asarray(gamma) * 1.0001))
    with pytest.raises(rundir.RunDirError, match="gamma.npy does not match"):
        runloop.resume_dir(regamma)
    with pytest.raises(rundir.RunDirError, match="not a jaxcrack run directory"):
        runloop.resume_dir(tmp_path)
    busy = copy("busy", lambda m, d: None)
    with files.DirLock(busy), pytest.raises(rundir.RunDirError, match="in use by another jaxcrack"):
        runloop.resume_dir(busy)  # a second process on the same directory is refused
    with pytest.raises(ValueError, match="checkpoint_every"):
        run_dir(tmp_path / "x", case, checkpoint_every=0)
    with pytest.raises(ValueError, match="keep_checkpoints"):
        run_dir(tmp_path / "x", case, keep_checkpoints=1)
    assert not (tmp_path / "x").exists()  # nothing written for invalid input


def test_failed_run_keeps_the_last_good_state(case, tmp_path):
    lat, prm, gamma, _ = case
    path = tmp_path / "fail"
    out = runloop.simulate_to_dir(
        path, lat, gamma, prm, max_events=2, maxiter=5, on_nonconvergence="raise"
    )
    assert out.status == "failed" and out.failed_event == 0
    assert "NonConvergenceError" in out.error and "event 0" in out.error
    m = json.loads((path / "run.json").read_text())
    assert m["status"] == "failed" and "event 0" in m["error"]
    res = jc.load_run(path)
    assert res.n_events == 0 and res.stop_reason == "failed"


def test_save_run_round_trip(case, tmp_path):
    ref = case[3]  # any SimulationResult, e.g. one lane of simulate_batch
    jc.save_run(ref, tmp_path / "saved")
    assert_same_result(jc.load_run(tmp_path / "saved"), ref)
    assert rundir.read_manifest(tmp_path / "saved")["status"] == "finished"
    with pytest.raises(rundir.RunDirError, match="save_run"):
        runloop.resume_dir(tmp_path / "saved")
    with pytest.raises(rundir.RunDirError, match="already holds"):
        jc.save_run(ref, tmp_path / "saved")
    jc.save_run(ref, tmp_path / "saved", overwrite=True)


def test_gamma_file_formats(tmp_path):
    lat = jc.TriangularLattice(4, 4)
    g = np.linspace(0.999, 1.001, lat.num_cells)
    np.save(tmp_path / "g.npy", g)
    np.savez(tmp_path / "g.npz", gamma=g)
    np.savetxt(tmp_path / "g.txt", g)
    for name in ("g.npy", "g.npz", "g.txt"):
        assert np.array_equal(rundir.load_gamma_file(tmp_path / name, lat), g)
    np.save(tmp_path / "short.npy", g[:-1])
    with pytest.raises(ValueError, match="gamma must have shape"):
        rundir.load_gamma_file(tmp_path / "short.npy", lat)
    with pytest.raises(ValueError, match="gamma_file .* does not exist"):
        rundir.load_gamma_file(tmp_path / "nope.npy", lat)


def test_tunables_are_recorded_per_session_and_carried_on_by_resume(case, finished, tmp_path):
    """A relaxation tunable set at the start reaches the relaxations (auto_switch=5 hands the
    6x6 relaxations to Newton after 5 L-BFGS steps, so the iteration counts change while the
    flips stay those of the default run), is recorded per session but not in the
    fingerprint, and an interrupted run resumed without tunables carries it on: the result
    equals the uninterrupted run's to the bit."""
    ropts = jc.RelaxOptions(auto_switch=5)
    whole = run_dir(tmp_path / "whole", case, relax_options=ropts).result
    ref = case[3]
    assert np.array_equal(whole.events.cell, ref.events.cell)
    assert not np.array_equal(whole.events.iterations, ref.events.iterations)
    m0 = json.loads((tmp_path / "whole" / "run.json").read_text())
    assert m0["sessions"][0]["tunables"] == {"auto_switch": 5}
    assert m0["sessions"][0]["relax_options"]["current_memory"] == jc.RelaxOptions().current_memory

    path = tmp_path / "run"
    n = {"k": 0}

    def stop():
        n["k"] += 1
        return n["k"] > 5

    run_dir(path, case, relax_options=ropts, checkpoint_every=100, should_stop=stop)
    res = runloop.resume_dir(path)
    assert res.status == "finished" and res.resumed_from == 5
    assert_same_result(res.result, whole)
    m = json.loads((path / "run.json").read_text())
    assert [s["tunables"] for s in m["sessions"]] == [{"auto_switch": 5}] * 2
    # the fingerprint is the default run's: tunables are not part of what defines the run
    plain = json.loads((finished[0] / "run.json").read_text())
    assert m["fingerprint"] == m0["fingerprint"] == plain["fingerprint"]
    assert plain["sessions"][0]["tunables"] == {}


def test_resume_changes_tunables_and_keep_and_refuses_bad_ones(case, tmp_path):
    path = tmp_path / "run"
    n = {"k": 0}

    def stop():
        n["k"] += 1
        return n["k"] > 3

    run_dir(path, case, checkpoint_every=1, should_stop=stop)
    before = (path / "run.json").read_text()
    for bad, msg in [
        ({"nope": 1}, "unknown relaxation tunable.*valid: auto_switch"),
        ({"solver": "newton"}, "unknown relaxation tunable.*run options"),
        ({"crawl_patience": 0}, "crawl_patience must be an integer >= 1"),
    ]:
        with pytest.raises(ValueError, match=msg):
            runloop.resume_dir(path, tunables=bad)
    with pytest.raises(ValueError, match="keep_checkpoints must be an integer >= 2"):
        runloop.resume_dir(path, keep_checkpoints=1)
    assert (path / "run.json").read_text() == before  # refused before anything was written
    res = runloop.resume_dir(path, tunables={"auto_switch": 5}, keep_checkpoints=4)
    assert res.status == "finished"
    # the default run's flips; the new tunable is recorded for the new session only
    assert np.array_equal(res.result.events.cell, case[3].events.cell)
    m = json.loads((path / "run.json").read_text())
    assert [s["tunables"] for s in m["sessions"]] == [{}, {"auto_switch": 5}]
    assert m["checkpointing"]["keep"] == 4
    assert [k for k, _ in checkpoints.list_checkpoints(path)] == [5, 6, 7, 8]
    with pytest.raises(ValueError, match="relax_options must have the run's solver"):
        run_dir(tmp_path / "x", case, relax_options=jc.RelaxOptions(solver="newton"))
    assert not (tmp_path / "x").exists()


def test_parse_tunable():
    from jaxcrack.options import parse_tunable, parse_tunables

    assert parse_tunable("crawl-lowrank=96") == ("crawl_lowrank", 96)
    assert parse_tunable("stiffness_ridge=1e-7") == ("stiffness_ridge", 1e-7)
    assert parse_tunable("descent_line_search=False") == ("descent_line_search", False)
    assert parse_tunable("linear_solver=blockchol") == ("linear_solver", "blockchol")
    with pytest.raises(ValueError, match="type bool"):
        parse_tunable("descent_line_search=1")
    assert parse_tunables(["current_memory=20", "crawl_patience=3", "current_memory=30"]) == {
        "current_memory": 30,
        "crawl_patience": 3,
    }
    assert parse_tunables(None) == {}


def test_resume_with_later_stops_continues_a_finished_run_as_one_run(case, tmp_path):
    # Run to 4 events, then move the stop to 8: the same run as one started with 8 (the
    # module's reference), to the bit; the fingerprint is kept and run.json records the move.
    lat, prm, gamma, ref = case
    path = tmp_path / "run"
    first = runloop.simulate_to_dir(
        path, lat, gamma, prm, gamma_source={"seed": 4}, max_events=4, snapshot_every=3,
        checkpoint_every=2,
    )  # fmt: skip
    assert first.status == "finished" and first.result.n_events == 4
    before = json.loads((path / "run.json").read_text())
    for bad, msg in [
        ({"solver": "newton"}, r"unknown stop condition.*\['solver'\].*max_events"),
        ({"max_events": 0}, "max_events must be an integer >= 1"),
        ({"max_events": 4}, "max_events must exceed the 4 events already run"),
        ({"stop_dry_fraction": 1.5}, r"stop_dry_fraction must lie in \(0.0, 1.0\]"),
        ([("max_events", 8)], "stops must be a dict"),
    ]:
        with pytest.raises(ValueError, match=msg):
            runloop.resume_dir(path, stops=bad)
    assert json.loads((path / "run.json").read_text()) == before  # refused before writing
    msgs = []
    res = runloop.resume_dir(
        path, stops={"max_events": 8}, callbacks=runloop.Callbacks(on_message=msgs.append)
    )
    assert res.status == "finished" and res.resumed_from == 4
    assert any("stop conditions changed: max_events = 8" in m for m in msgs)
    assert_same_result(res.result, ref)
    assert_same_result(jc.load_run(path), ref)
    m = json.loads((path / "run.json").read_text())
    assert m["fingerprint"] == before["fingerprint"] and m["options"] == before["options"]
    assert m["stops"] == {"max_events": 8}
    assert [s.get("stops") for s in m["sessions"]] == [None, {"max_events": 8}]
    assert rundir.verify_run(path, m) == []
    # The run now expects its current stop; the one it was started with is a different one.
    with pytest.raises(rundir.RunDirError, match="max_events"):
        runloop.resume_dir(path, expect={"max_events": 4})
    again = runloop.resume_dir(path, expect={"max_events": 8})
    assert again.status == "finished" and again.result.n_events == 8


def test_resume_with_a_later_p_max_goes_on_from_the_last_stable_pressure(case, tmp_path):
    # Stopped by p_max between two events, then moved past the reference's last event: the
    # events of the run started with the later p_max (the search goes on from the last
    # stable pressure, the state it had reached there).
    lat, prm, gamma, ref = case
    p = np.asarray(ref.events.p)
    k = int(np.flatnonzero(np.diff(p) > 0)[0])  # events 0..k, then a higher pressure
    p_cut = 0.5 * (p[k] + p[k + 1])
    path = tmp_path / "run"
    first = runloop.simulate_to_dir(
        path, lat, gamma, prm, gamma_source={"seed": 4}, max_events=8, snapshot_every=3,
        p_max=p_cut,
    )  # fmt: skip
    assert first.result.stop_reason == "p_max" and first.result.n_events == k + 1
    full = jc.simulate(lat, gamma, prm, progress=False, **OPTS, p_max=float(p[-1]) + 1e-9)
    res = runloop.resume_dir(path, stops={"p_max": float(p[-1]) + 1e-9})
    assert res.status == "finished"
    a, b = res.result, full
    assert a.n_events == b.n_events == ref.n_events
    # The pressure steps before the stop were taken in the first session and belong to no
    # event: the next event counts those of the new session only. Every other column, the
    # observables and the final state are the run's to the bit.
    per_step = ("p_steps", "p_step_grad_evals", "p_steps_converged")
    for name in a.events._fields:
        x, y = getattr(a.events, name), getattr(b.events, name)
        if name in per_step:
            assert np.array_equal(np.delete(x, k + 1), np.delete(y, k + 1)), name
        else:
            assert np.array_equal(x, y), name
    assert 0 < a.events.p_steps[k + 1] < b.events.p_steps[k + 1]
    for name in a.observables._fields:
        assert np.array_equal(getattr(a.observables, name), getattr(b.observables, name)), name
    assert np.array_equal(a.u, b.u) and np.array_equal(a.phi, b.phi) and a.p == b.p


@pytest.mark.parametrize("name", ["stop_dry_fraction", "stop_depth"])
def test_resume_dropping_a_stop_of_the_dry_region_gives_the_run_without_it(case, tmp_path, name):
    # Stopped by the dry fraction (or the depth) that event 3 reaches, then the condition is
    # dropped: the module's reference run (8 events) to the bit.
    lat, prm, gamma, ref = case
    obs = "dry_fraction" if name == "stop_dry_fraction" else "X_max"
    values = np.asarray(getattr(ref.observables, obs))
    k = int(np.flatnonzero(values[1:] > values[:-1])[0]) + 1  # the first event that raises it
    path = tmp_path / "run"
    first = runloop.simulate_to_dir(
        path, lat, gamma, prm, gamma_source={"seed": 4}, **OPTS, **{name: float(values[k])}
    )
    assert first.result.stop_reason == name and first.result.n_events == k + 1
    res = runloop.resume_dir(path, stops={name: None})
    assert_same_result(res.result, ref)
    assert json.loads((path / "run.json").read_text())["stops"] == {name: None}


def test_resume_with_stops_that_leave_a_met_condition_keeps_the_run_as_it_is(case, tmp_path):
    # Finished by max_events: moving another condition changes nothing (no extra event), and
    # a moved condition that the state already meets is refused (the run would have ended
    # earlier), before anything is written.
    lat, prm, gamma, ref = case
    path = tmp_path / "run"
    runloop.simulate_to_dir(
        path, lat, gamma, prm, gamma_source={"seed": 4}, max_events=4, snapshot_every=3
    )
    res = runloop.resume_dir(path, stops={"stop_depth": 0.99})
    assert res.result.n_events == 4 and res.result.stop_reason == "max_events"
    assert_same_result(res.result, jc.load_run(path))
    before = (path / "run.json").read_text()
    reached = float(ref.observables.dry_fraction[3])
    with pytest.raises(ValueError, match="stop_dry_fraction = .* is already met after event 4"):
        runloop.resume_dir(path, stops={"stop_dry_fraction": reached})
    assert (path / "run.json").read_text() == before
