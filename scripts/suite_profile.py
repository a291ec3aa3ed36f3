"""Where the test suite's time goes: the report of tests/conftest.py's opt-in profile.

Run the suite with the profile on (a cold compile cache, as CI has), then read it::

    rm -rf /tmp/jaxcrack-tests-jax-cache-*
    JAXCRACK_COMPILE_REPORT=/tmp/suite.jsonl JAXCRACK_COMPILE_REPORT_HASH=1 python -m pytest -q
    python scripts/suite_profile.py /tmp/suite.jsonl [--top 25]

It prints the totals (wall seconds of the tests summed over workers, and the seconds JAX spent
tracing, lowering and compiling in the test processes), one row per test module, one row per
compiled program name, and, where the report has module hashes, the seconds spent compiling a
program that the same process had compiled before (a compile-cache miss that should not
happen) and the seconds spent compiling programs that another worker compiled too (what a
persistent cache could save; programs with host callbacks never reach it).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys


def load(path: str) -> list[dict]:
    """The report's rows, one per test; each has ``test``, ``wall_s``, ``trace_s``,
    ``lower_s``, ``compile_s``, ``worker`` and ``compiles`` (``[name, seconds, hash|None]``)."""
    rows = []
    with open(path) as f:
        for k, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{k}: not a JSON line ({e})") from None
            missing = {"test", "wall_s", "trace_s", "lower_s", "compile_s", "worker"} - set(row)
            if missing:
                raise ValueError(f"{path}:{k}: a report row lacks {sorted(missing)}")
            row.setdefault("compiles", [])
            rows.append(row)
    if not rows:
        raise ValueError(f"{path} holds no report rows: was JAXCRACK_COMPILE_REPORT set?")
    return rows


def summarise(rows: list[dict]) -> dict:
    """Totals, per-module and per-program tables, and the duplicate compiles (see the module
    docstring). Seconds are summed over workers."""
    jax_s = ("trace_s", "lower_s", "compile_s")
    total = {k: sum(r[k] for r in rows) for k in ("wall_s", *jax_s)}
    total["tests"] = len(rows)
    modules: dict = collections.defaultdict(
        lambda: {"tests": 0, "wall_s": 0.0, "jax_s": 0.0, "workers": set()}
    )
    programs: dict = collections.defaultdict(lambda: {"compiles": 0, "seconds": 0.0})
    by_hash: dict = collections.defaultdict(list)  # (worker, hash) -> seconds of each compile
    workers_of: dict = collections.defaultdict(set)
    for r in rows:
        m = modules[r["test"].split("::")[0]]
        m["tests"] += 1
        m["wall_s"] += r["wall_s"]
        m["jax_s"] += sum(r[k] for k in jax_s)
        m["workers"].add(r["worker"])
        for name, secs, *h in r["compiles"]:
            programs[name]["compiles"] += 1
            programs[name]["seconds"] += secs
            if h and h[0]:
                by_hash[(r["worker"], h[0])].append(secs)
                workers_of[h[0]].add(r["worker"])
    again = sum(sum(s[1:]) for s in by_hash.values())
    shared = sum(
        max(s)
        for (w, h), s in by_hash.items()
        if len(workers_of[h]) > 1 and w != min(workers_of[h])
    )
    return {
        "total": total,
        "modules": dict(modules),
        "programs": dict(programs),
        "hashed": bool(by_hash),
        "recompiled_in_process_s": again,
        "compiled_in_another_worker_too_s": shared,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report", help="the JSON-lines file JAXCRACK_COMPILE_REPORT named")
    ap.add_argument("--top", type=int, default=25, help="rows per table (default 25)")
    a = ap.parse_args(argv)
    if a.top < 1:
        ap.error(f"--top must be >= 1, got {a.top}")
    try:
        s = summarise(load(a.report))
    except (OSError, ValueError) as e:
        print(f"suite_profile: {e}", file=sys.stderr)
        return 2
    t = s["total"]
    jax_total = t["trace_s"] + t["lower_s"] + t["compile_s"]
    print(
        f"{t['tests']} tests, {t['wall_s']:.0f} s of test wall time over all workers; JAX in the "
        f"test processes: trace {t['trace_s']:.0f} s, lower {t['lower_s']:.0f} s, compile "
        f"{t['compile_s']:.0f} s ({jax_total / t['wall_s']:.0%} of the wall time)"
    )
    print("\n| module | tests | wall s | JAX s | worker |\n|---|---|---|---|---|")
    mods = sorted(s["modules"].items(), key=lambda kv: -kv[1]["wall_s"])[: a.top]
    for name, m in mods:
        w = ",".join(sorted(m["workers"]))
        print(f"| {name} | {m['tests']} | {m['wall_s']:.1f} | {m['jax_s']:.1f} | {w} |")
    print("\n| program | compiles > 0.5 s | seconds |\n|---|---|---|")
    progs = sorted(s["programs"].items(), key=lambda kv: -kv[1]["seconds"])[: a.top]
    for name, p in progs:
        print(f"| {name} | {p['compiles']} | {p['seconds']:.1f} |")
    if s["hashed"]:
        print(
            f"\nsame program compiled again in one process: {s['recompiled_in_process_s']:.1f} s;"
            f" compiled by more than one worker: {s['compiled_in_another_worker_too_s']:.1f} s"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
