#!/usr/bin/env python
"""The runs of a run store (``--store rundir``) as a Markdown table, from the committed packs.

One row per ``<out>/runs/<key>.tar.xz``: lattice, K, G, dgamma, status, events, the last
(p-1)/dgamma and dry fraction, X_max, compute time (all sessions) and unconverged
relaxations, read from the pack's manifest and events.csv (nothing is unpacked or run).

Usage::

    python scripts/reproduce/paper_status.py                  # docs/reproduction/paper
    python scripts/reproduce/paper_status.py --out /tmp/repro
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import tarfile
from pathlib import Path

DEFAULT = Path(__file__).resolve().parents[2] / "docs" / "reproduction" / "paper"
HEADER = (
    "| run | lattice | K | G | dgamma | status | events | (p-1)/dgamma | dry fraction | X_max "
    "| compute | unconverged |"
)


def pack_rows(out: Path) -> list[dict]:
    rows = []
    for pack in sorted((out / "runs").glob("*.tar.xz")):
        with tarfile.open(pack, "r:xz") as tar:
            m = json.load(tar.extractfile("run.json"))
            events = list(csv.DictReader(io.TextIOWrapper(tar.extractfile("events.csv"))))
        last = events[-1] if events else {}
        rows.append(
            {
                "run": pack.name.split(".")[0],
                "lattice": f"{m['lattice']['nx']}x{m['lattice']['ny']}",
                "K": m["params"]["K"],
                "G": m["params"]["G"],
                "dgamma": m["params"]["dgamma"],
                "status": m["status"],
                "events": int(m["n_events"]),
                "reduced_p": float(last["(p-1)/dgamma"]) if last else None,
                "dry_fraction": float(last["dry_fraction"]) if last else 0.0,
                "X_max": float(last["X_max"]) if last else 0.0,
                "compute_s": float(m.get("wall_time_s") or 0.0),
                "unconverged": sum(
                    1 for e in events if e["converged"] != "1" or e["p_steps_converged"] != "1"
                ),
            }
        )
    return rows


def table(rows) -> str:
    lines = [HEADER, "|" + "---|" * 12]
    for r in rows:
        rp = "-" if r["reduced_p"] is None else f"{r['reduced_p']:.3f}"
        lines.append(
            f"| {r['run']} | {r['lattice']} | {r['K']:g} | {r['G']:g} | {r['dgamma']:g} "
            f"| {r['status']} | {r['events']} | {rp} | {r['dry_fraction']:.3f} "
            f"| {r['X_max']:.3f} | {r['compute_s'] / 60:.1f} min | {r['unconverged']} |"
        )
    total = sum(r["compute_s"] for r in rows)
    lines.append(f"\n{len(rows)} runs, {total / 3600:.2f} h of compute in all.")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT, help=f"the store (default {DEFAULT})")
    args = ap.parse_args(argv)
    if not (args.out / "runs").is_dir():
        print(f"no packs: {args.out / 'runs'} does not exist", file=sys.stderr)
        return 1
    print(table(pack_rows(args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
