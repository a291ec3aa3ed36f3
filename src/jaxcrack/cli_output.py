"""Terminal output of the ``jaxcrack`` commands: the progress bar and log lines of a run
(:class:`Reporter`), the SIGINT/SIGTERM stop flag (:class:`StopFlag`), and the run-loop
callbacks and warning printer that report through them.
"""

from __future__ import annotations

import json
import signal
import sys

from .cli_parser import PROG

__all__ = ["Reporter", "StopFlag", "run_callbacks", "warning_printer", "info_lines"]


class Reporter:
    """Progress bar (tqdm, stderr) and log lines (stdout) for one run."""

    def __init__(self, *, quiet, progress, total=None, initial=0, dgamma=1.0):
        self.quiet = quiet
        show = (sys.stderr.isatty() and not quiet) if progress is None else bool(progress)
        self.bar = None
        self.dgamma = dgamma
        self.n_warn = 0
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                total=total,
                initial=initial,
                unit="event",
                desc=PROG,
                dynamic_ncols=True,
                file=sys.stderr,
            )

    def log(self, text):
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.write(text, file=sys.stdout)
        else:
            print(text, flush=True)

    def warn(self, text):
        self.n_warn += 1
        if self.n_warn > 20:
            if self.n_warn == 21:
                text = "further warnings are counted in run.json (n_nonconverged), not printed"
            else:
                return
        if self.bar is not None:
            self.bar.write(f"warning: {text}", file=sys.stderr)
        else:
            print(f"warning: {text}", file=sys.stderr, flush=True)

    def on_event(self, ev, runner):
        self.last, self.last_index = ev.record, ev.index
        if self.bar is not None:
            from .invasion import progress_fields

            self.bar.update(1)
            self.bar.set_postfix(progress_fields(ev.record, runner.params), refresh=False)

    def on_snapshot(self, snap, path):
        r = getattr(self, "last", None)
        obs = ""
        if r is not None and snap.event == int(getattr(self, "last_index", -2)) + 1:
            obs = f", dry fraction {float(r.dry_fraction):.4f}, X_max {float(r.X_max):.3f}"
        self.log(
            f"snapshot after event {snap.event}: p = {snap.p:.9g}, (p-1)/dgamma = "
            f"{(snap.p - 1) / self.dgamma:.4f}{obs} -> {path.parent.name}/{path.name}"
        )

    def on_checkpoint(self, n, path):
        if self.bar is None:  # with a bar the count is visible; keep logs short
            self.log(f"checkpoint after {n} events -> {path.parent.name}/{path.name}")

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class StopFlag:
    """SIGINT/SIGTERM set a flag checked at event boundaries; a second SIGINT aborts."""

    def __init__(self, report):
        self.signum = None
        self.report = report
        self.old = {}

    def __call__(self) -> bool:
        return self.signum is not None

    def _handler(self, signum, frame):
        if self.signum is not None:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.signum = signum
        name = signal.Signals(signum).name
        self.report.log(
            f"{name}: stopping at the next event boundary and writing a checkpoint "
            "(Ctrl-C again aborts without one)"
        )

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, h in self.old.items():
            signal.signal(sig, h)


def run_callbacks(rep):
    """The :class:`~jaxcrack.runloop.Callbacks` that report a run on ``rep`` (a
    :class:`Reporter`)."""
    from .runloop import Callbacks

    def on_start(runner, manifest):
        # the run's own dgamma for the (p-1)/dgamma of the log (a sweep runs many)
        rep.dgamma = float(manifest["params"]["dgamma"])

    return Callbacks(
        on_start=on_start,
        on_event=rep.on_event,
        on_snapshot=rep.on_snapshot,
        on_checkpoint=rep.on_checkpoint,
        on_message=lambda text: rep.warn(text) if text.startswith("warning") else rep.log(text),
    )


def warning_printer(rep):
    """A ``warnings.showwarning`` that prints through ``rep.warn`` (counted, capped)."""

    def show(message, category, filename, lineno, file=None, line=None):
        rep.warn(str(message))

    return show


def info_lines(s: dict, tunables: dict) -> list[str]:
    """The lines that ``jaxcrack info DIR`` prints for the summary ``s`` of
    :func:`jaxcrack.rundir.run_summary` and the last session's ``tunables``."""
    m = s["manifest"]
    p = m["params"]
    # The current options (options.current_options; this module imports no NumPy).
    o = {**m["options"], **m.get("stops", {})}
    v = m["versions"]
    lat = m["lattice"]
    lines = [
        f"run directory  {s['path']}" + (f"  (label: {m['label']})" if m.get("label") else ""),
        f"status         {m['status']}"
        + (f", stop reason {m['stop_reason']}" if m["status"] != "running" else "")
        + (f"; error: {m['error']}" if m.get("error") else ""),
        f"lattice        {lat['nx']} x {lat['ny']} vertices ({2 * lat['ny'] * (lat['nx'] - 1)} "
        "cells)",
        "parameters     "
        + ", ".join(f"{k} = {p[k]:g}" for k in ("K", "G", "dgamma", "nu", "b"))
        + f", dp = {p['dp']:.6g}",
        f"gamma          {json.dumps(m['gamma'].get('source'))}, sha256 "
        f"{m['gamma']['sha256'][:16]}...",
        "options        " + ", ".join(f"{k} = {o[k]}" for k in o if o[k] is not None),
        *(
            [
                "stops moved    "
                + ", ".join(f"{k} = {v}" for k, v in m["stops"].items())
                + " (set on resume; the run was started with "
                + ", ".join(f"{k} = {m['options'].get(k)}" for k in m["stops"])
                + ")"
            ]
            if m.get("stops")
            else []
        ),
        f"versions       jaxcrack {v.get('jaxcrack')}, jax {v.get('jax')}, jaxlib "
        f"{v.get('jaxlib')}, numpy {v.get('numpy')}, x64 {v.get('x64')}, backend "
        f"{v.get('backend')}",
        f"created        {m.get('created')}, updated {m.get('updated')}, "
        f"{len(m.get('sessions', []))} session(s), compute {m.get('wall_time_s', 0):.1f} s",
    ]
    tun = tunables
    lines.append(
        "tunables       "
        + (", ".join(f"{k} = {v}" for k, v in tun.items()) if tun else "the package defaults")
        + " (last session)"
    )
    ck = ", ".join(
        f"{c['n_events']} ({'ok' if c['valid'] else 'CORRUPT'})" for c in s["checkpoints"]
    )
    lines.append(f"checkpoints    after events: {ck or 'none'}")
    lines.append(
        f"snapshots      {len(s['snapshots'])} (after events {s['snapshots'][:8]}"
        + (" ...)" if len(s["snapshots"]) > 8 else ")")
    )
    st = s["state"]
    if st is not None:
        lines.append(
            f"last state     {st['n_events']} events, p = {st['p']:.9g}, (p-1)/dgamma = "
            f"{st['(p-1)/dgamma']:.4f}, dry fraction {st['dry_fraction']:.4f}, X_max "
            f"{st['X_max']:.3f}, X_0 {st['X_0']:.4f}, all converged {st['all_converged']}"
        )
    else:
        lines.append("last state     no valid checkpoint")
    lines += [f"WARNING        {p}" for p in s["problems"]]
    return lines
