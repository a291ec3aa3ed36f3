#!/usr/bin/env python
"""Run every reproduction script (Figs. 2-8) at one scale and write ``timings.json``.

The Fig. 6 sweep is computed once: ``fig6`` runs it, then ``fig5`` and ``fig7`` take its runs
from the cache (``<out>/.cache``), so their wall times are small.

Usage::

    nohup python scripts/reproduce/run_all.py --scale small > reproduce.log 2>&1 &
"""

from __future__ import annotations

import importlib
import json
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

ORDER = (
    "fig8_L_over_c",
    "fig2_drying",
    "fig6_alpha_vs_invG",
    "fig5_delta_x",
    "fig7_alpha_vs_Gamma",
    "fig3_KG_snapshots",
    "fig4_dgamma_snapshots",
)


def main(argv=None):
    ap = common.parser(__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", choices=ORDER, help="run only these scripts")
    args = common.resolve(ap.parse_args(argv))
    fwd = ["--scale", args.scale, "--out", str(args.out), "--store", args.store]
    fwd += ["--workers", str(args.workers)]
    if args.no_cache:
        fwd.append("--no-cache")
    if args.draw_unfinished:
        fwd.append("--draw-unfinished")
    for flag, values in (("--tunable", args.tunable), ("--stop", args.stop)):
        for v in values or ():
            fwd += [flag, v]
    if args.keep_checkpoints is not None:
        fwd += ["--keep-checkpoints", str(args.keep_checkpoints)]
    if args.progress is not None:
        fwd.append("--progress" if args.progress else "--no-progress")
    timings, failed, interrupted = {}, [], False
    t_all = time.time()
    for name in args.only or ORDER:
        t = time.time()
        print(f"== {name} ({time.strftime('%H:%M:%S')})", flush=True)
        try:
            importlib.import_module(name).main(fwd)
        except common.Interrupted as exc:
            # Checkpointed and packed: the next call continues; the later scripts wait for it.
            print(f"== {name}: {exc}", flush=True)
            failed.append(name)
            interrupted = True
            timings[name] = time.time() - t
            break
        except SystemExit as exc:
            # A refusal of one script (a --stop that one of its runs cannot take) ends that
            # script only; its message names the run.
            print(f"== {name}: {exc}", flush=True)
            failed.append(name)
        except Exception:
            traceback.print_exc()
            failed.append(name)
        timings[name] = time.time() - t
        print(f"== {name}: {timings[name]:.1f} s", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = {
        "scale": args.scale,
        "wall_s": timings,
        "total_s": time.time() - t_all,
        "failed": failed,
        "machine": common.machine(),
    }
    if not args.only and not interrupted:
        (out / "timings.json").write_text(json.dumps(rec, indent=1) + "\n")
    print(json.dumps(rec, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
