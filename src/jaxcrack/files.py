"""File primitives of the run and sweep directories: atomic writes, checksummed ``.npz`` files,
JSON bytes, SHA-256 sums, the directory lock, and the crash-test hook.

**Atomic writes.** :func:`atomic_write` writes a file whole into a temporary file in the same
folder (``.NAME.tmp-PID``), flushes and fsyncs it, renames it over its final name with
:func:`os.replace` (atomic on POSIX file systems) and fsyncs the folder. A reader therefore sees
either the previous complete file or the new complete file, never a torn one, whatever moment
the process is killed. :func:`remove_temp_files` removes the temporary files a killed process
left behind.

**Checksummed npz.** :func:`npz_bytes` adds the array ``checksum`` (:func:`array_checksum`, a
SHA-256 over the other arrays) and :func:`read_npz` verifies it, so a file damaged later (a
truncated copy, a bad disk) is detected (:class:`CheckpointError`).

**Lock.** :class:`DirLock` holds an exclusive ``flock`` on ``DIR/.lock`` so that two processes
never write one directory (:class:`RunDirError` otherwise).

**Crash test.** For tests, the environment variable ``_JAXCRACK_CRASH_TEST=STAGE:K`` makes the
process kill itself with SIGKILL at the ``K``-th checkpoint write (:data:`crash_test`), ``STAGE``
being ``write`` (half of the temporary file written), ``rename`` (temporary file complete, not
renamed) or ``after`` (renamed, old checkpoints and run.json not yet updated; see
:mod:`jaxcrack.runloop`). ``_JAXCRACK_SLOW_START=SECONDS`` makes a new run sleep that long
after it took its directory lock and before its start relaxation (:func:`slow_start_test`), so
that tests can start a second process on the same directory within that window.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io as _io
import json
import os
import signal
import time
import zipfile
from pathlib import Path

import numpy as np

__all__ = [
    "RunDirError",
    "CheckpointError",
    "array_checksum",
    "sha256_bytes",
    "file_sha256",
    "fsync_dir",
    "atomic_write",
    "remove_temp_files",
    "npz_bytes",
    "read_npz",
    "json_bytes",
    "utc_now",
    "DirLock",
    "CrashTest",
    "crash_test",
    "slow_start_test",
]


class RunDirError(ValueError):
    """A run directory cannot be used as asked (missing, another run, different parameters,
    another major version of jaxcrack, in use by another process, ...). The message says why."""


class CheckpointError(RuntimeError):
    """A checkpoint or snapshot file is truncated, corrupted or belongs to another run."""


def array_checksum(arrays: dict) -> str:
    """SHA-256 (hex) over ``arrays`` except the key ``"checksum"``.

    For each name in sorted order: the UTF-8 name, the dtype string (``a.dtype.str``), the
    shape as ``repr(tuple)``, then the C-order bytes. This is the recipe to verify a file
    without jaxcrack::

        z = np.load(path); h = hashlib.sha256()
        for k in sorted(set(z.files) - {"checksum"}):
            a = np.ascontiguousarray(z[k])
            for part in (k.encode(), a.dtype.str.encode(), repr(a.shape).encode(), a.tobytes()):
                h.update(part)
        assert h.hexdigest() == str(z["checksum"])
    """
    h = hashlib.sha256()
    for k in sorted(set(arrays) - {"checksum"}):
        a = np.ascontiguousarray(arrays[k])
        for part in (k.encode(), a.dtype.str.encode(), repr(a.shape).encode(), a.tobytes()):
            h.update(part)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    """SHA-256 (hex) of ``data``."""
    return hashlib.sha256(data).hexdigest()


def file_sha256(f) -> str:
    """SHA-256 (hex) of the file ``f``, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(f, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fsync_dir(path: Path) -> None:
    """fsync the folder ``path`` (so that a rename in it is durable); a no-op where folders
    cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


class CrashTest:
    """Test hook: SIGKILL this process at the K-th checkpoint write (see module docstring)."""

    def __init__(self):
        spec = os.environ.get("_JAXCRACK_CRASH_TEST", "")
        self.stage, self.at = None, None
        if spec:
            stage, _, k = spec.partition(":")
            self.stage, self.at = stage, int(k or 1)
        self.count = 0

    def next_checkpoint(self):
        self.count += 1

    def maybe(self, stage):
        if self.stage == stage and self.count == self.at:
            os.kill(os.getpid(), signal.SIGKILL)


crash_test = CrashTest()


def slow_start_test() -> None:
    """Test hook: sleep ``$_JAXCRACK_SLOW_START`` seconds (if set) at the start of a run."""
    delay = os.environ.get("_JAXCRACK_SLOW_START", "")
    if delay:
        time.sleep(float(delay))


def atomic_write(path: Path, data: bytes, *, crash: bool = False) -> None:
    """Write ``data`` to ``path``: temp file in the same folder, fsync, rename, fsync folder.
    ``crash``: this write is a checkpoint write that :data:`crash_test` may interrupt. An
    ``OSError`` (full disk, read-only folder) removes the temporary file and names ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            if crash and crash_test.stage == "write" and crash_test.count == crash_test.at:
                fh.write(data[: len(data) // 2])
                fh.flush()
                os.fsync(fh.fileno())
                crash_test.maybe("write")
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if crash:
            crash_test.maybe("rename")
        os.replace(tmp, path)
    except OSError as exc:
        # A full disk or a read-only folder: drop the partial file (it would hold the space)
        # and name the file the error is about.
        try:
            tmp.unlink()
        except OSError:
            pass
        raise OSError(exc.errno, exc.strerror, str(path)) from exc
    fsync_dir(path.parent)


def remove_temp_files(*folders: Path) -> None:
    """Remove the temporary files of :func:`atomic_write` (``.NAME.tmp-PID``) in ``folders``."""
    for d in folders:
        if d.is_dir():
            for f in d.iterdir():
                if f.name.startswith(".") and ".tmp-" in f.name:
                    f.unlink()


def npz_bytes(arrays: dict) -> bytes:
    """An ``.npz`` file of ``arrays`` plus their ``checksum`` (:func:`array_checksum`)."""
    arrays = dict(arrays)
    arrays["checksum"] = np.asarray(array_checksum(arrays))
    buf = _io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def read_npz(path: Path, kind: str) -> dict:
    """Load every array of a checksummed npz, or raise :class:`CheckpointError` (``kind``
    names the file in the message)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise CheckpointError(
            f"{kind} {path} cannot be read ({type(exc).__name__}: {exc})"
        ) from exc
    if "checksum" not in arrays:
        raise CheckpointError(f"{kind} {path} has no checksum")
    if array_checksum(arrays) != str(arrays["checksum"]):
        raise CheckpointError(f"{kind} {path} fails its SHA-256 checksum (corrupted)")
    return arrays


def json_bytes(obj) -> bytes:
    """``obj`` as indented JSON (NaN refused) with a final newline, UTF-8."""
    return (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


class DirLock:
    """An exclusive ``flock`` on ``DIR/.lock`` for the life of a run, so that two processes
    never write one run directory. The kernel drops it when the process dies (even by SIGKILL).
    Where ``fcntl`` is missing (Windows) it does nothing."""

    def __init__(self, path: Path):
        self.fh = None
        try:
            import fcntl
        except ImportError:  # pragma: no cover
            return
        try:
            fh = open(path / ".lock", "a+")
        except OSError as exc:
            raise RunDirError(
                f"cannot write to {path} ({exc.strerror or exc}); choose a writable directory"
            ) from None
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            who = fh.read().strip() or "?"
            fh.close()
            raise RunDirError(
                f"{path} is in use by another jaxcrack process (pid {who}); wait for it to end"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        self.fh = fh

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.fh is not None:
            self.fh.close()
            self.fh = None
