"""Quenched disorder of the drying resistance gamma_m."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_range, is_concrete, require_x64
from .lattice import TriangularLattice

__all__ = ["random_gamma", "as_key", "check_gamma", "warn_gamma_range", "SEED_MAX"]

SEED_MAX = 2**63 - 1  # the largest integer seed jax.random.key accepts (a C long)


def as_key(seed_or_key):
    """A typed PRNG key from an integer seed or an existing key (typed or raw ``uint32[2]``)."""
    require_x64()
    if isinstance(seed_or_key, (bool, np.bool_)):
        raise ValueError(f"seed must be an integer or a jax PRNG key, got {seed_or_key!r}")
    if isinstance(seed_or_key, (int, np.integer)):
        if not 0 <= seed_or_key <= SEED_MAX:
            raise ValueError(
                f"seed must be an integer in [0, 2**63 - 1 = {SEED_MAX}], got {seed_or_key}"
            )
        return jax.random.key(int(seed_or_key))
    if isinstance(seed_or_key, jax.Array) and jnp.issubdtype(
        seed_or_key.dtype, jax.dtypes.prng_key
    ):
        return seed_or_key
    arr = np.asarray(seed_or_key) if is_concrete(seed_or_key) else seed_or_key
    if getattr(arr, "dtype", None) == np.uint32 and getattr(arr, "shape", None) == (2,):
        return jax.random.wrap_key_data(jnp.asarray(arr))
    raise ValueError(
        f"seed must be a non-negative integer or a jax PRNG key, got {type(seed_or_key).__name__}"
    )


def random_gamma(seed_or_key, lattice: TriangularLattice, dgamma):
    """Drying resistances ``gamma_m`` i.i.d. uniform on ``[1 - dgamma, 1 + dgamma]``.

    Args:
      seed_or_key: integer seed or jax PRNG key.
      lattice: the lattice (only ``num_cells`` is used).
      dgamma: disorder half-width in ``(0, 1)``.
    Returns:
      ``(M,)`` float64.
    """
    require_x64()
    check_range("dgamma", dgamma, 0.0, 1.0)
    key = as_key(seed_or_key)
    return jax.random.uniform(
        key, (lattice.num_cells,), jnp.float64, minval=1.0 - dgamma, maxval=1.0 + dgamma
    )


def check_gamma(gamma, lattice: TriangularLattice, *, batched: bool = False):
    """Validate a user-given gamma array: shape ``(M,)`` (or ``(B, M)``), finite, positive."""
    require_x64()
    arr = np.asarray(gamma, dtype=np.float64)
    want = "(B, M)" if batched else "(M,)"
    ok_ndim = arr.ndim == (2 if batched else 1)
    if not ok_ndim or arr.shape[-1] != lattice.num_cells:
        raise ValueError(
            f"gamma must have shape {want} with M = {lattice.num_cells}, got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError("gamma must be finite (found nan or inf)")
    if np.any(arr <= 0):
        raise ValueError("gamma must be > 0 everywhere")
    return arr


def warn_gamma_range(gamma, dgamma) -> bool:
    """Warn (``RuntimeWarning``) when gamma leaves ``[1 - dgamma, 1 + dgamma]``, the range the
    model's dgamma describes (the analytic onset pressure, the hardness condition and
    ``(p-1)/dgamma`` assume it). Returns True when it did."""
    require_x64()
    arr = np.asarray(gamma, dtype=np.float64)
    dg = float(dgamma)
    lo, hi = float(arr.min()), float(arr.max())
    tol = 1e-12
    if lo >= 1.0 - dg - tol and hi <= 1.0 + dg + tol:
        return False
    warnings.warn(
        f"gamma lies in [{lo:.6g}, {hi:.6g}], outside [1 - dgamma, 1 + dgamma] = "
        f"[{1 - dg:.6g}, {1 + dg:.6g}]: the analytic onset pressure, the hardness condition "
        "and (p-1)/dgamma describe uniform disorder inside that range",
        RuntimeWarning,
        stacklevel=2,
    )
    return True
