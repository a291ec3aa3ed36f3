"""Model parameters as an immutable pytree."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_positive, check_range, is_concrete

__all__ = ["Params", "DEFAULT_B", "DP_PER_DGAMMA"]

DEFAULT_B = 1.0e4
DP_PER_DGAMMA = 1.0 / 500.0


def _check_number(name, x) -> None:
    """``ValueError`` for a boolean or a string where a number is wanted (NumPy would read
    ``True`` as 1 and ``"1e4"`` as 10000)."""
    if x is None or isinstance(x, jax.core.Tracer):
        return
    kind = getattr(np.asarray(x), "dtype", None)
    if isinstance(x, (bool, str, bytes)) or (kind is not None and kind.kind in "bSUO"):
        raise ValueError(f"{name} must be a number, got {x!r}")


@jax.tree_util.register_pytree_node_class
class Params:
    """Parameters of the scaled model (the paper's tilde quantities).

    Args:
      K: scaled bulk coefficient ``K~ > 0`` of eq. (fe).
      G: scaled rigidity ``G~ >= 0`` of eq. (fe).
      dgamma: half-width of the uniform disorder of ``gamma_m`` in ``[1-dgamma, 1+dgamma]``,
        in ``(0, 1)``.
      nu: exponent of the homogeneous elasticity, eq. (g:homogenerous); ``nu > 1``
        (2: third-order elasticity, 3/2: Hertz contacts). Static.
      b: smoothing constant of eq. (g:numerical), ``b > 0`` (paper: 1e4). Static.
      dp: pressure increment ``> 0``; pressures live on the grid ``p_n = n dp``.
        Default ``dgamma / 500`` as in the paper.

    ``K``, ``G``, ``dgamma`` and ``dp`` are pytree leaves, so ``jax.grad`` and ``jax.vmap`` work
    over them; ``nu`` and ``b`` are static. Validation runs only on concrete values.
    A negative Poisson ratio (``2G > nu(nu+1)K``, Appendix B) is allowed with a warning.
    """

    __slots__ = ("K", "G", "dgamma", "dp", "nu", "b")

    def __init__(self, K, G, dgamma, nu: float = 2.0, b: float = DEFAULT_B, dp=None):
        for name, x in (("K", K), ("G", G), ("dgamma", dgamma), ("nu", nu), ("b", b), ("dp", dp)):
            _check_number(name, x)
        check_positive("K", K)
        check_positive("G", G, strict=False)
        check_range("dgamma", dgamma, 0.0, 1.0)
        if isinstance(nu, jax.core.Tracer) or isinstance(b, jax.core.Tracer):
            raise ValueError("nu and b are static parameters and cannot be traced")
        check_range("nu", nu, 1.0, float("inf"))
        check_positive("b", b)
        if dp is None:
            dp = dgamma * DP_PER_DGAMMA
        else:
            check_positive("dp", dp)
        if is_concrete((K, G)) and jnp.any(2 * jnp.asarray(G) > nu * (nu + 1) * jnp.asarray(K)):
            warnings.warn(
                f"2G > nu(nu+1)K (G={G!r}, K={K!r}, nu={nu}): the isotropic compressed state has "
                "a negative Poisson ratio (Appendix B of the paper)",
                stacklevel=2,
            )
        if is_concrete((dp, dgamma)) and np.any(np.asarray(dp) > np.asarray(dgamma)):
            warnings.warn(
                f"dp = {dp!r} exceeds dgamma = {dgamma!r}: the pressure grid p_n = n dp steps "
                "over the disorder range [1 - dgamma, 1 + dgamma] in one or two steps, so flips "
                "are lumped or missed (default dp = dgamma/500)",
                stacklevel=2,
            )
        self.K, self.G, self.dgamma, self.dp = K, G, dgamma, dp
        self.nu, self.b = float(nu), float(b)

    def tree_flatten(self):
        return (self.K, self.G, self.dgamma, self.dp), (self.nu, self.b)

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        obj.K, obj.G, obj.dgamma, obj.dp = children
        obj.nu, obj.b = aux
        return obj

    def replace(self, **changes) -> Params:
        """A copy with some fields changed (validated again)."""
        kw = dict(K=self.K, G=self.G, dgamma=self.dgamma, nu=self.nu, b=self.b, dp=self.dp)
        kw.update(changes)
        return Params(**kw)

    def __repr__(self) -> str:
        return (
            f"Params(K={self.K!r}, G={self.G!r}, dgamma={self.dgamma!r}, nu={self.nu!r}, "
            f"b={self.b!r}, dp={self.dp!r})"
        )
