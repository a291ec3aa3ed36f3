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
