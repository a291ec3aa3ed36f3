"""Input validation shared by the public entry points.

Every check runs on concrete (non-traced) values before anything is compiled and raises a
``ValueError`` that names the parameter and its valid range.
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["require_x64", "setup_process", "is_concrete", "check_positive", "check_range"]


def require_x64() -> None:
    """Raise unless JAX runs in float64.

    The flip decisions compare margins ``p (1 + tr U) - gamma`` of order 1e-6; float32 (eps ~ 1e-7)
    cannot resolve them. Switch x64 on before using jaxcrack::

        import jax
        jax.config.update("jax_enable_x64", True)

    or set the environment variable ``JAX_ENABLE_X64=1``.
    """
    if not jax.config.read("jax_enable_x64"):
        raise RuntimeError(
            "jaxcrack needs float64: call jax.config.update('jax_enable_x64', True) before using "
            "jaxcrack (or set JAX_ENABLE_X64=1). Flip decisions compare margins of ~1e-6, which "
            "float32 cannot resolve."
        )


def setup_process() -> None:
    """JAX settings for a process that jaxcrack owns (the command line, sweep workers, the
    reproduction scripts): float64, and CPU computations dispatched synchronously.

    The default solvers solve Newton's systems on the host through ``jax.pure_callback``
    (:func:`jaxcrack.newton.sparse_solve`). With CPU async dispatch on, a process that had run
    two relaxation programs hung once inside that callback (0 % CPU, on ``np.asarray`` of its
    argument; the known class of jax-ml/jax#25861), and finished with it off. It must be set
    before the CPU backend starts; later it has no effect. The demo takes the same wall time
    either way (docs/benchmarks.md, "Host callbacks and CPU async dispatch"). Library users in
    their own processes decide for themselves (README, "float64 is required").
    """
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_enable_async_dispatch", False)


def is_concrete(x) -> bool:
    """True unless ``x`` (or a leaf of it) is a JAX tracer."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _values(name, x):
    arr = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return arr


def check_positive(name: str, x, *, strict: bool = True) -> None:
    """``x > 0`` (strict) or ``x >= 0`` elementwise, on concrete values only."""
    if not is_concrete(x):
        return
    arr = _values(name, x)
    bad = arr <= 0 if strict else arr < 0
    if np.any(bad):
        rng = "> 0" if strict else ">= 0"
        raise ValueError(f"{name} must be {rng}, got {x!r}")


def check_range(name: str, x, lo: float, hi: float, *, closed: tuple[bool, bool] = (False, False)):
    """``lo < x < hi`` elementwise (bounds closed where asked), on concrete values only."""
    if not is_concrete(x):
        return
    arr = _values(name, x)
    lo_ok = arr >= lo if closed[0] else arr > lo
    hi_ok = arr <= hi if closed[1] else arr < hi
    if not np.all(lo_ok & hi_ok):
        lb = "[" if closed[0] else "("
        rb = "]" if closed[1] else ")"
        raise ValueError(f"{name} must lie in {lb}{lo}, {hi}{rb}, got {x!r}")
