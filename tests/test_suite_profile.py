"""scripts/suite_profile.py reads the report of tests/conftest.py's opt-in profile: totals,
per-module and per-program sums, and the two kinds of duplicate compile, on a hand-made report
whose answers are known; bad reports are refused with the file and line named."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("suite_profile", ROOT / "scripts/suite_profile.py")
suite_profile = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(suite_profile)


def _row(test, worker, wall, compiles, trace=0.5, lower=0.25):
    comp = sum(c[1] for c in compiles)
    return {
        "test": test,
        "wall_s": wall,
        "trace_s": trace,
        "lower_s": lower,
        "compile_s": comp,
        "compiles": compiles,
        "worker": worker,
    }


ROWS = [
    # gw0 compiles program A, then compiles it again (a cache miss), and B
    _row("tests/test_a.py::t1", "gw0", 10.0, [["jit(advance)", 6.0, "A"]]),
    _row("tests/test_a.py::t2", "gw0", 8.0, [["jit(advance)", 5.0, "A"], ["jit(f)", 1.0, "B"]]),
    # gw1 compiles A too (what a shared persistent cache could save: 4 s) and C
    _row("tests/test_b.py::t1", "gw1", 7.0, [["jit(advance)", 4.0, "A"], ["jit(g)", 2.0, "C"]]),
]


def _write(tmp_path, rows):
    path = tmp_path / "report.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_sums_and_duplicates_of_a_known_report(tmp_path, capsys):
    s = suite_profile.summarise(suite_profile.load(_write(tmp_path, ROWS)))
    assert s["total"]["tests"] == 3 and s["total"]["wall_s"] == 25.0
    assert s["total"]["compile_s"] == 18.0 and s["total"]["trace_s"] == 1.5
    assert s["modules"]["tests/test_a.py"]["tests"] == 2
    assert s["modules"]["tests/test_a.py"]["wall_s"] == 18.0
    assert s["modules"]["tests/test_a.py"]["jax_s"] == 2 * 0.75 + 12.0
    assert s["programs"]["jit(advance)"] == {"compiles": 3, "seconds": 15.0}
    assert s["recompiled_in_process_s"] == 5.0  # A's second compile in gw0
    assert s["compiled_in_another_worker_too_s"] == 4.0  # A in gw1
    assert suite_profile.main([str(_write(tmp_path, ROWS)), "--top", "2"]) == 0
    out = capsys.readouterr().out
    assert "3 tests, 25 s" in out and "| jit(advance) | 3 | 15.0 |" in out
    assert "| jit(g) |" in out and "| jit(f) |" not in out  # --top 2: C (2 s) before B (1 s)
    assert "compiled again in one process: 5.0 s" in out


def test_a_report_without_hashes_has_no_duplicate_line(tmp_path, capsys):
    rows = [dict(r, compiles=[[n, t, None] for n, t, _ in r["compiles"]]) for r in ROWS]
    assert suite_profile.main([str(_write(tmp_path, rows))]) == 0
    assert "compiled again" not in capsys.readouterr().out


def test_bad_reports_are_refused_with_the_place_named(tmp_path, capsys):
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert suite_profile.main([str(empty)]) == 2
    assert "JAXCRACK_COMPILE_REPORT" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(ROWS[0]) + "\n{not json\n")
    assert suite_profile.main([str(bad)]) == 2
    assert "bad.jsonl:2" in capsys.readouterr().err
    short = tmp_path / "short.jsonl"
    short.write_text(json.dumps({"test": "x"}) + "\n")
    assert suite_profile.main([str(short)]) == 2
    assert "lacks" in capsys.readouterr().err
    assert suite_profile.main([str(tmp_path / "missing.jsonl")]) == 2
    with pytest.raises(SystemExit):
        suite_profile.main([str(empty), "--top", "0"])
