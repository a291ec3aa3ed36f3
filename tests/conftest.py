import os
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")

# One persistent JAX compilation cache for the whole test session: this process, the
# pytest-xdist workers and every subprocess (CLI, sweep workers, notebook kernel, scripts)
# inherit it through the environment. Entries are keyed by the HLO, the compile options and
# the jax/jaxlib versions, so a code change compiles afresh and an entry is never stale; the
# directory lives in the system temp dir and may be deleted at any time. Executables with host
# callbacks (the default solver's SciPy Newton direction, RelaxOptions.linear_solver) are
# never written, so those still compile in every process. Set JAX_COMPILATION_CACHE_DIR
# yourself to use another directory.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    os.path.join(tempfile.gettempdir(), f"jaxcrack-tests-jax-cache-{os.getuid()}"),
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
jax.config.update(
    "jax_persistent_cache_min_entry_size_bytes",
    int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]),
)

# With pytest-xdist (--dist loadfile: a module's tests, and so its module-scoped fixtures, stay
# on one worker) the modules are handed out in collection order (pyproject passes
# --no-loadscope-reorder: xdist would otherwise hand out the modules with the most tests first,
# leaving the long one- and two-test subprocess modules for the end); the long ones go first,
# longest first (cold-cache seconds measured on 2 cores), so that no worker is left with a long
# module at the end. Serial runs get the same order.
_FIRST = (
    "test_solver_simulate.py",
    "test_calibrate.py",
    "test_solver_contract.py",
    "test_sensitivity.py",
    "test_notebook.py",
    "test_invasion.py",
    "test_relax.py",
    "test_sharding.py",
    "test_energy.py",
    "test_sweep.py",
    "test_cli.py",
    "test_bench.py",
    "test_precond.py",
    "test_resume.py",
    "test_relax_descent.py",
    "test_rundir_safety.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(_FIRST)))


# Opt-in profile of where the suite's time goes (scripts/suite_profile.py reads it): with
# JAXCRACK_COMPILE_REPORT=FILE every test, in every xdist worker, appends one JSON line with its
# wall time, the seconds JAX spent tracing, lowering and compiling inside it (jax.monitoring's
# compile events) and each compile over 0.5 s by name. With JAXCRACK_COMPILE_REPORT_HASH=1 each
# compile is also named by a hash of its module (through a private JAX function, so only
# here), which shows whether one process compiles the same program twice. Subprocesses (CLI,
# notebook, scripts) are not counted: their time is only in the test's wall time.
_REPORT = os.environ.get("JAXCRACK_COMPILE_REPORT")
if _REPORT:
    import hashlib
    import json
    import time

    import pytest

    _EVENTS = {
        "/jax/core/compile/jaxpr_trace_duration": "trace_s",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
        "/jax/core/compile/backend_compile_duration": "compile_s",
    }
    _sums = dict.fromkeys(_EVENTS.values(), 0.0)
    _compiles = []
    _last_hash = [None]  # the module being compiled (set by _hashed)

    def _listen(event, duration, **kwargs):
        key = _EVENTS.get(event)
        if key is not None:
            _sums[key] += duration
            if key == "compile_s" and duration > 0.5:
                name = str(kwargs.get("fun_name"))
                _compiles.append([name, round(duration, 2), _last_hash[0]])

    jax.monitoring.register_event_duration_secs_listener(_listen)

    if os.environ.get("JAXCRACK_COMPILE_REPORT_HASH"):
        from jax._src import compiler as _compiler

        _compile_or_get_cached = _compiler.compile_or_get_cached

        def _hashed(backend, computation, *args, **kwargs):
            # Callback pointers sit in backend_config and differ between traces.
            text = "\n".join(
                ln for ln in str(computation).splitlines() if "backend_config" not in ln
            )
            _last_hash[0] = hashlib.sha256(text.encode()).hexdigest()[:12]
            return _compile_or_get_cached(backend, computation, *args, **kwargs)

        _compiler.compile_or_get_cached = _hashed

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        for key in _sums:
            _sums[key] = 0.0
        _compiles.clear()
        start = time.perf_counter()
        yield
        row = {"test": item.nodeid, "wall_s": time.perf_counter() - start, **_sums}
        row["compiles"] = list(_compiles)
        row["worker"] = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(_REPORT, "a") as f:
            f.write(json.dumps(row) + "\n")
