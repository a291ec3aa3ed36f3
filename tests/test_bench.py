"""The benchmark harness (scripts/bench_relax.py) runs and reports every column.

No timing assertions: benchmarks are not timed tests (issue 4).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxcrack as jc

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "bench_relax.py"

SOLVER_COLUMNS = (
    "events_run",
    "subset",
    "grad_evals_median",
    "grad_evals_mean",
    "iterations_median",
    "wall_ms_median",
    "wall_ms_mean",
    "compile_s",
    "grad_norm_median",
    "grad_norm_max",
    "converged_fraction",
    "accuracy_max_dtrU",
    "accuracy_median_dtrU",
    "accuracy_max_dtrU_stiff",
    "flat_cells_max",
    "dE_max",
)
PER_EVENT = (
    "event",
    "iterations",
    "grad_evals",
    "grad_norm",
    "converged",
    "wall_s",
    "dtrU",
    "dtrU_stiff",
    "flat_cells",
)
REFERENCE = (
    "events",
    "ref_gtol",
    "wall_s",
    "ref_converged_fraction",
    "ref_grad_norm_max",
    "ref_not_converged_events",
)
S4_COLUMNS = (
    "lanes",
    "events_total",
    "wall_s",
    "events_per_s",
    "compile_s",
    "single_lane_events_per_s",
    "batch_speedup",
    "converged_fraction",
    "grad_evals_median",
)
MICRO = (
    "bytes_total",
    "bound_us_dram",
    "value_and_grad_us",
    "grad_us",
    "in_loop_value_and_grad_us",
    "ratio_in_loop",
)


def _pick_solvers():
    solvers = [s for s in jc.SOLVERS if s != "auto"]
    picked = [s for s in ("lbfgs", "jaxopt-lbfgs") if s in solvers]
    return picked or solvers[:2]


# The harness treats every solver name alike; for the reference trajectory, the default row and
# S4 the test takes plain L-BFGS (--reference-solver is there for this): "auto" calls SciPy from
# its compiled programs, so the persistent cache cannot hold them and the subprocess compiled
# each afresh (~35 s in all); plain L-BFGS's programs compile in a few seconds and are cached.
REFERENCE_SOLVER = "lbfgs"
S4_SOLVER = "lbfgs"


def test_bench_quick(tmp_path):
    solvers = _pick_solvers()
    out = tmp_path / "bench.json"
    md = tmp_path / "bench.md"
    cmd = [
        sys.executable,
        str(SCRIPT),
        "--quick",
        "--events",
        "2",
        "--scenarios",
        "S1,S4,micro",
        "--solvers",
        ",".join(solvers),
        "--reference-solver",
        REFERENCE_SOLVER,
        "--s4-solvers",
        S4_SOLVER,
        "--out",
        str(out),
        "--markdown",
        str(md),
    ]
    env = dict(os.environ, JAX_ENABLE_X64="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "jax.devices()" in proc.stdout
    res = json.loads(out.read_text())

    for key in ("cpu", "cores", "jax", "jaxlib", "devices", "loadavg_start"):
        assert key in res["machine"], key
    s1 = res["scenarios"]["S1"]
    for key in REFERENCE:
        assert key in s1["reference"], key
    assert s1["reference"]["events"] >= 1
    assert set(solvers) <= set(s1["solvers"])
    assert s1["default_solver"] == REFERENCE_SOLVER and s1["default_solver"] in s1["solvers"]
    for name, row in s1["solvers"].items():
        assert row["error"] is None, (name, row["error"])
        for col in SOLVER_COLUMNS:
            assert col in row and row[col] is not None, (name, col)
        assert row["events_run"] == len(row["per_event"]) >= 1
        for ev in row["per_event"]:
            for col in PER_EVENT:
                assert col in ev, (name, col)
        assert 0.0 <= row["converged_fraction"] <= 1.0
    if "jaxopt-lbfgs" in solvers:
        r = s1["ratios_vs_jaxopt_lbfgs"]
        assert r is not None and r["common_events"] >= 1
        for key in ("grad_evals_ratio", "wall_speedup", "accuracy_default", "accuracy_baseline"):
            assert r[key] is not None, key

    s4 = res["scenarios"]["S4"]["solvers"][S4_SOLVER]
    assert s4["error"] is None, s4["error"]
    for col in S4_COLUMNS:
        assert s4.get(col) is not None, col

    assert res["micro"]["bandwidth_numpy_copy_GBps"] > 0
    assert len(res["micro"]["sizes"]) == 2
    for size in res["micro"]["sizes"].values():
        for col in MICRO:
            assert size.get(col) is not None, col

    text = md.read_text()
    assert "#### S1" in text and "#### S4" in text and "Energy + gradient" in text
    for name in solvers:
        assert f"| {name}" in text


def test_bench_lanes_and_p_search_scripts(tmp_path):
    """The two issue-11 harnesses run in-process at a tiny size and report consistent counts:
    the batch and the serial runs make the same number of flips, the utilisation bound lies in
    (0, 1], and the two pressure searches give the same flips."""
    import importlib.util

    def load(name):
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    out = tmp_path / "lanes.json"
    argv = ["--n", "6", "--seeds", "2", "--events", "3", "--solver", "plbfgs", "--out", str(out)]
    load("bench_lanes").main(argv + ["--transitions", "lanes", "loop"])
    for row in json.loads(out.read_text())["runs"]:
        assert row["batch_events"] == row["serial_events"] == row["machine_events"] == 6
        assert 0 < row["utilisation_upper_bound"] <= 1
        assert row["machine_transitions"] == "lanes"
        for by in row["machine_by_transitions"].values():
            assert 0 < by["lane_utilisation"] <= by["live_lane_utilisation"] <= 1
            assert by["machine_same_flips"] == 2 and by["machine_events"] == 6
    row = load("bench_p_search").compare("fig2", 6, 4, 10, solver="plbfgs")
    assert row["same_flips"] and row["bisect"]["p_step_relaxations"] > 0
    assert row["bisect"]["p_step_relaxations"] < row["step"]["p_step_relaxations"]
    # The prepared GPU call (scripts/bench_gpu.py) at a tiny size on the CPU: every part runs
    # and reports, within its budget.
    out = tmp_path / "gpu.json"
    small = ["--n", "6", "--big-n", "6", "--ensemble-n", "6", "--seeds", "2", "--dry", "0.2"]
    load("bench_gpu").main(small + ["--solver", "plbfgs", "--budget", "120", "--out", str(out)])
    res = json.loads(out.read_text())
    for part in (*res["whole_runs"].values(), res["big_run"]):
        assert part["events"] >= 1 and part["nonconverged"] == 0 and part["bands"], part
    for mode in ("machine", "vmap"):
        row = res["ensemble"][mode]
        assert row["lanes"] == 2 and row["events_total"] >= 2 and row["mode"] == mode
    assert 0 < res["ensemble"]["machine"]["lane_utilisation"] <= 1
    assert res["meta"]["backend"] == jax.default_backend()
    # The whole-run harness (scripts/bench_late.py): a spec equal to the default options names
    # the same run, so the flips agree; every band reports its cost per event in gradient
    # equivalents (wall time per event over the in-loop time of one gradient evaluation) and,
    # with --count-ops, the counted cost: plbfgs applies its FFT preconditioner at least once
    # per iteration, so the counts can not be empty, and the cost is at least the evaluations.
    # With two seeds it also summarises the ensemble: the same runs give paired differences of
    # zero in every statistic, and each seed's rows are kept.
    out = tmp_path / "late.json"
    late = ["--n", "6", "--dry", "0.2", "--cache", str(tmp_path / "late"), "--out", str(out)]
    specs = ["--solvers", "plbfgs", "plbfgs:descent_line_search=true", "--count-ops"]
    load("bench_late").main(late + specs + ["--seeds", "0:2"])
    for case in json.loads(out.read_text())["cases"].values():
        assert sorted(case["seeds"]) == ["0", "1"]
        assert json.dumps(case["runs"]) == json.dumps(case["seeds"]["0"])
        ens = case["ensemble"]["specs"]["plbfgs:descent_line_search=true"]
        assert ens["same_flips_seeds"] == [0, 1] and not ens["parting_events"], ens
        assert ens["rejoined_seeds"] == [] and case["runs"]["plbfgs"]["final_cells_differing"] == 0
        stats = case["seeds"]["1"]["plbfgs"]["statistics"]
        assert {"alpha_prime", "X_max", "p_scaled_at_dry_0.1"} <= set(stats), stats
        assert set(ens["paired_diff_mean"]) == set(stats)
        assert all(v == 0 for v in ens["paired_diff_mean"].values() if v == v), ens
        assert ens["wall_ratio_median"] > 0 and ens["grad_evals_ratio_median"] == 1.0, ens
        fc = case["factorization"]
        assert min(fc[k] for k in ("value_and_grad_in_loop_us", "two_loop_in_loop_us")) > 0
        assert (
            fc["solve_in_loop_us"] > 0 and fc["two_loop_memory"] == jc.RelaxOptions().current_memory
        )
        units = ("fft_solve_in_loop_us", "fft_factorize_in_loop_us", "matvec_in_loop_us")
        assert min(fc[k] for k in (*units, "host_solve_us")) > 0, fc
        for row in case["runs"].values():
            assert row["same_flips_as_reference"] and row["events"] >= 1, row
            assert all(b["median_cost_grads"] > 0 for b in row["bands"].values()), row
            assert row["fft_solves"] >= row["flip_iterations"] > 0, row
            assert row["fft_factorisations"] >= row["events"] and row["factorisations"] == 0, row
            assert row["counted_cost_grads"] > row["total_grad_evals"], row
            assert all(
                b["median_counted_cost_grads"] >= b["median_grad_evals"]
                for b in row["bands"].values()
            ), row


def test_bench_replay_repeats_the_runs_relaxations(tmp_path):
    """scripts/bench_replay.py imposes a run's flips from one of its checkpoints (or from its
    events.csv): with the run's own solver it repeats the run's relaxations, evaluation for
    evaluation, pressure steps included; a second spec is compared with the first at every
    event, and auto-current's factorisations are counted."""
    import importlib.util

    from jaxcrack.runloop import simulate_to_dir

    lat = jc.TriangularLattice(6, 6)
    prm = jc.Params(1e4, 1e3, 1e-2)
    run = tmp_path / "run"
    simulate_to_dir(
        run,
        lat,
        jc.random_gamma(0, lat, prm.dgamma),
        prm,
        solver="plbfgs",
        max_events=6,
        checkpoint_every=2,
        keep_checkpoints=5,
    )
    spec = importlib.util.spec_from_file_location("bench_replay", ROOT / "scripts/bench_replay.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(
        [
            str(run),
            "--start",
            "2",
            "--stop",
            "6",
            "--solvers",
            "plbfgs",
            "--out",
            str(tmp_path / "replay.json"),
        ]
    )
    ck = mod.checkpoint_at(run, None)
    rows = out["runs"]["plbfgs"]["rows"]
    assert [r["grad_evals"] for r in rows] == ck["event_grad_evals"][2:6].tolist()
    assert [r["p_step_grad_evals"] for r in rows] == ck["event_p_step_grad_evals"][2:6].tolist()
    assert sum(ck["event_p_steps"][2:6]) > 0  # the window has pressure steps to repeat
    assert out["runs"]["plbfgs"]["nonconverged"] == []
    assert all(r["factorisations"] == 0 for r in rows)  # plbfgs never factors
    # With the run's own solver every flip of the run is the candidate of the state before it,
    # at the margin the run recorded (the replayed relaxations are the run's).
    assert out["runs"]["plbfgs"]["flips_not_candidate"] == []
    assert all(r["run_flip_is_candidate"] for r in rows)
    np.testing.assert_allclose(
        [r["run_flip_margin"] for r in rows], ck["event_margin"][2:6], rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(
        [r["candidate_margin"] for r in rows], [r["run_flip_margin"] for r in rows]
    )
    out = mod.main(
        [str(run), "--start", "2", "--stop", "6", "--events", str(run / "events.csv")]
        + ["--solvers", "plbfgs", "auto-current", "--out", str(tmp_path / "replay2.json")]
    )
    assert [r["grad_evals"] for r in out["runs"]["plbfgs"]["rows"]] == [
        r["grad_evals"] for r in rows
    ]
    other = out["runs"]["auto-current"]["rows"]
    # Every auto-current relaxation factors its warm start's stiffness at least once.
    assert all(r["factorisations"] >= 1 for r in other), other
    for r in other:
        assert r["converged"] and r["same_next_candidate"], r
        assert r["wet_margin_diff"] <= 1e-10 and abs(r["energy_diff"]) <= 1e-12, r
    # --settle-start relaxes the checkpoint's state once more first; the run's state is
    # converged, so that relaxation stops at once and the replay is the one above.
    out = mod.main(
        [str(run), "--start", "2", "--stop", "6", "--settle-start", "--solvers", "plbfgs"]
        + ["--out", str(tmp_path / "replay3.json")]
    )
    settled = out["runs"]["plbfgs"]["settled_start"]
    assert settled["converged"] and settled["iterations"] == 0, settled
    assert out["runs"]["plbfgs"]["rows"][0]["grad_evals"] == rows[0]["grad_evals"]
    assert [r["run_flip_margin"] for r in out["runs"]["plbfgs"]["rows"]] == [
        r["run_flip_margin"] for r in rows
    ]
    # A replay stopped after event 3 and resumed from its saved state repeats the rest of
    # the replay above, relaxation for relaxation.
    state = tmp_path / "state.npz"
    common = ["--events", str(run / "events.csv"), "--solvers", "plbfgs"]
    mod.main(
        [str(run), "--start", "2", "--stop", "4", "--save-state", str(state)]
        + common
        + ["--out", str(tmp_path / "replay_part.json")]
    )
    assert int(np.load(state)["n_events"]) == 4
    out = mod.main(
        [str(run), "--stop", "6", "--resume-state", str(state), "--save-state", str(state)]
        + common
        + ["--out", str(tmp_path / "replay4.json")]
    )
    assert out["start"] == 4 and int(np.load(state)["n_events"]) == 6
    resumed = out["runs"]["plbfgs"]["rows"]
    for key in ("grad_evals", "p_step_grad_evals", "run_flip_margin", "candidate_margin"):
        assert [r[key] for r in resumed] == [r[key] for r in rows[2:]], key
    with pytest.raises(SystemExit, match="spec"):
        mod.main(
            [str(run), "--stop", "6", "--resume-state", str(state), "--solvers", "lbfgs"]
            + ["--out", str(tmp_path / "replay5.json")]
        )


def test_bench_precond_reports_every_piece_and_the_two_solves_agree(tmp_path):
    from jaxcrack.runloop import simulate_to_dir

    sys.path.insert(0, str(ROOT / "scripts"))
    import bench_precond

    lat = jc.TriangularLattice(6, 6)
    run = tmp_path / "run"
    simulate_to_dir(
        run,
        lat,
        jc.random_gamma(0, lat, 1e-2),
        jc.Params(1e4, 1e3, 1e-2),
        max_events=3,
        solver="lbfgs",
    )
    (ck,) = sorted((run / "checkpoints").glob("*.npz"))[-1:]
    rec = bench_precond.main(
        ["--checkpoint", str(ck), "--n", "6", "--K", "1e4", "--G", "1e3", "--dgamma", "1e-2"]
    )
    keys = (
        "grad",
        "hess_blocks",
        "blockchol_factor",
        "blockchol_solve",
        "superlu_factor",
        "superlu_solve",
    )
    assert set(rec["ms"]) == set(keys) and all(rec["ms"][k] > 0 for k in keys)
    assert rec["in_grads"]["grad"] == 1.0
    # The same system (ridge 1e-8 of the largest diagonal entry), two direct solvers.
    assert rec["solve_rel_diff_blockchol_superlu"] < 1e-8


def test_bench_factor_reuse_repeats_the_run_and_counts_its_factorisations(tmp_path):
    """scripts/bench_factor_reuse.py at a tiny size: its teacher-forced replay repeats the
    run's relaxations iteration for iteration and finds the run's flip as the candidate at
    every event; every relaxation that iterates builds at least one factorisation, and a
    fresh first round that converges is the whole relaxation."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "bench_factor_reuse", ROOT / "scripts" / "bench_factor_reuse.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "reuse.json"
    mod.main(["--n", "6", "--dry", "0.1", "--cases", "ip", "--out", str(out)])
    res = json.loads(out.read_text())["ip"]
    s = res["summary"]
    assert s["events"] >= 3 and s["candidates_ok"] == s["flips_equal_to_run"] == s["events"], s
    assert s["factorisations"] >= s["relaxations_that_iterate"] > 0, s
    for r in res["relaxations"]:
        if r["fresh_converged"]:
            assert (r["fresh_iterations"], r["converged"]) == (r["iterations"], True), r
    fr = s["first_round"]
    assert fr["oracle_cost_grads"] <= min(fr["fresh_cost_grads"], fr["stale_cost_grads"])


def test_late_bodies_finds_a_block_held_only_through_cells_past_the_band():
    """scripts/late_bodies.py on a made state: the rows above a strip of cells stretched past
    the band of g form one detached body, and moving that body rigidly is reported as the
    detached bodies' rigid motion (share 1); the census adds up."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("late_bodies", ROOT / "scripts/late_bodies.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    lat = jc.TriangularLattice(8, 8)
    b = 1e4
    row = np.arange(lat.num_vertices) // lat.ny  # 0 at the surface, nx - 1 the fixed row
    u0 = np.zeros((lat.num_vertices, 2))
    u1 = u0.copy()
    u1[row <= 3, 0] -= 1e-3  # rows 0-3 lifted: the cells between rows 3 and 4 stretch
    phi = np.zeros(lat.num_cells)
    c = mod.census(lat, b, u1, phi)
    stretched = (row[lat.cells].min(axis=1) == 3) & (row[lat.cells].max(axis=1) == 4)
    above = row[lat.cells].max(axis=1) <= 3
    assert c["wet_past_band"] == stretched.sum() and c["detached_cells"] == above.sum()
    assert c["detached_clusters"] == 1 and c["anchored_clusters"] == 1
    assert c["anchored_cells"] + c["detached_cells"] + c["wet_past_band"] == lat.num_cells
    assert c["floating_vertices"] == 0
    m = mod.motion(lat, b, u0, u1)
    assert m["detached_rigid"] == pytest.approx(1.0, abs=1e-12)
    assert m["max_abs_du"] == pytest.approx(1e-3)
    assert m["wrapping_clusters"] == 2  # the lifted rows and the rows below go round
    shares = [m[k] for k in m if k not in ("max_abs_du", "wrapping_clusters")]
    assert sum(shares) == pytest.approx(1.0, abs=1e-12) and min(shares) >= -1e-12
    # a rotation-free shear of the lifted rows is deformation, not rigid motion
    u2 = u1.copy()
    u2[row <= 3, 1] += 1e-4 * (3 - row[row <= 3])
    m2 = mod.motion(lat, b, u1, u2)
    assert m2["detached_deformation"] > 0.1
    # one cell is one triangle in unwrapped coordinates, also across the periodic seam
    raw = np.ptp(lat.positions[lat.cells][:, :, 1], axis=1)
    assert raw.max() > lat.ny / 2  # some cells straddle the seam
    for k in range(lat.num_cells):
        pos, wraps = mod.unwrapped(lat, lat.cells[[k]])
        assert not wraps and np.ptp(pos[lat.cells[k], 1]) <= 1.0 + 1e-12


def test_bench_parting_compares_two_specs_and_tightens_both_states(tmp_path):
    """scripts/bench_parting.py takes two RelaxOptions specs (solver[:field=value...]), runs
    both to the same event and reports each state as it is and tightened by Newton to
    max|grad| <= 1e-12: a tightened state is converged and no higher in J~ (Newton descends),
    and two specs that relax to one minimum meet there."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "bench_parting", ROOT / "scripts/bench_parting.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    specs = ["auto-current", "auto-current:contact_window=1"]
    out = mod.main(["--case", "ip", "--n", "6", "--events", "3", "--solvers", *specs])
    assert out["same_phi"] and out["same_p_index"]
    tight = out["tightened"]
    for s in specs:
        assert tight[s]["converged"] and tight[s]["max_grad"] <= 1e-12
        assert tight[s]["J"] <= out["runs"][s]["J"] + 1e-12
        assert out["runs"][s]["max_grad"] <= 1e-9
    assert tight["max_du"] < 1e-6
    assert tight["path"]["barrier_above_higher_end"] < 1e-12
    with pytest.raises(SystemExit):
        mod.main(["--events", "3", "--solvers", "auto-current:no_such_field=1", "auto"])
