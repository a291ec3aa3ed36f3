"""Closed-form results of the paper, as differentiable JAX functions (scaled units).

All functions take scalars or broadcastable arrays and use the homogeneous ``g`` of
eq. (g:homogenerous); the lattice's smoothed ``g`` agrees with it whenever ``b |tr U| > 1``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import lax

from ._checks import require_x64
from .lattice import TriangularLattice

__all__ = [
    "U_a",
    "fe_uniaxial",
    "U_i",
    "fe_isotropic",
    "max_invasion_drive",
    "hardness_threshold",
    "air_invades",
    "onset_pressure",
    "onset_index",
    "surface_gamma_min",
    "surface_onset_pressure",
    "g_nu",
    "gamma_parameter",
    "poisson_ratio",
    "uniaxial_displacement",
    "crack_pressure_thick_layer",
]


def U_a(p, K, G, nu=2.0):
    """Uniaxial compressive strain ``U~_a = -(2p/((nu+1)(K+G)))^(1/nu)``, eq. (Ua)."""
    require_x64()
    return -((2.0 * p / ((nu + 1.0) * (K + G))) ** (1.0 / nu))


def fe_uniaxial(p, K, G, nu=2.0):
    """Elastic energy density of the uniaxial state, ``-p U_a/(nu+1)``, eq. (Ua)."""
    require_x64()
    return -p * U_a(p, K, G, nu) / (nu + 1.0)


def U_i(p, K, nu=2.0):
    """Isotropic volumetric strain of wet cells at ``G = 0``, eq. (Ui)."""
    require_x64()
    return -((2.0 * p / ((nu + 1.0) * K)) ** (1.0 / nu))


def fe_isotropic(p, K, nu=2.0):
    """Elastic energy density of the isotropic state, ``-p U_i/(nu+1)``, eq. (Ui:fe)."""
    require_x64()
    return -p * U_i(p, K, nu) / (nu + 1.0)


def max_invasion_drive(K, G, nu=2.0):
    """``max_p p (1 + U_a(p))``: the largest drying drive of the uniaxial state.

    Reached at ``U_a = -nu/(nu+1)``, i.e. ``p* = (nu+1)(K+G)/2 (nu/(nu+1))^nu``; the value is
    ``p*/(nu+1)``.
    """
    require_x64()
    p_star = 0.5 * (nu + 1.0) * (K + G) * (nu / (nu + 1.0)) ** nu
    return p_star / (nu + 1.0)


def hardness_threshold(dgamma, nu=2.0):
    """Right-hand side of eq. (hardness condition for air invasion):
    ``2 (1 + 1/nu)^nu (1 - dgamma)``; air never invades when ``K + G`` is below it."""
    require_x64()
    return 2.0 * (1.0 + 1.0 / nu) ** nu * (1.0 - dgamma)


def air_invades(K, G, gamma_min, nu=2.0):
    """Whether ``p (1 + U_a(p))`` ever reaches ``gamma_min`` (exact form of the hardness
    condition for the smallest surface resistance ``gamma_min``)."""
    require_x64()
    return max_invasion_drive(K, G, nu) >= gamma_min


def onset_pressure(K, G, dgamma=None, nu=2.0, *, gamma_min=None, iterations=60):
    """Smallest ``p`` with ``p (1 + U_a(p)) = gamma_min``, eq. (air invasion condition).

    ``gamma_min`` defaults to ``1 - dgamma`` (the paper's form for a long surface). Solved on
    the increasing branch ``U_a > -nu/(nu+1)`` by safeguarded Newton iterations (bisection
    fallback), so it is differentiable with ``jax.grad`` through the fixed iteration count.
    Returns ``nan`` where air never invades.
    """
    require_x64()
    if gamma_min is None:
        if dgamma is None:
            raise ValueError("onset_pressure needs dgamma or gamma_min")
        gamma_min = 1.0 - dgamma
    K, G, gamma_min = jnp.broadcast_arrays(*map(jnp.asarray, (K, G, gamma_min)))
    p_hi = 0.5 * (nu + 1.0) * (K + G) * (nu / (nu + 1.0)) ** nu  # peak of the drive
    ok = max_invasion_drive(K, G, nu) >= gamma_min

    def drive(p):
        return p * (1.0 + U_a(p, K, G, nu)) - gamma_min

    def newton_or_bisect(_, c):
        p, lo, hi = c
        f = drive(p)
        lo = jnp.where(f < 0, p, lo)
        hi = jnp.where(f >= 0, p, hi)
        dfdp = 1.0 + U_a(p, K, G, nu) * (1.0 + 1.0 / nu)
        newton = p - f / jnp.where(dfdp > 0, dfdp, 1.0)
        inside = (newton > lo) & (newton < hi) & (dfdp > 0)
        return jnp.where(inside, newton, 0.5 * (lo + hi)), lo, hi

    # A fori_loop, not an unrolled Python loop: the unrolled form takes ~10 s to compile under vmap.
    p0 = jnp.minimum(gamma_min, 0.5 * p_hi)
    p, _, _ = lax.fori_loop(0, iterations, newton_or_bisect, (p0, jnp.zeros_like(p_hi), p_hi))
    return jnp.where(ok, p, jnp.nan)


def surface_gamma_min(lattice: TriangularLattice, gamma) -> float:
    """The smallest drying resistance of the top-surface cells: ``gamma`` ``(M,)``, or
    ``(B, M)`` for all lanes together (concrete values; float)."""
    require_x64()
    g = np.asarray(gamma, dtype=np.float64)
    return float(np.min(g[..., lattice.top_cells]))


def surface_onset_pressure(lattice: TriangularLattice, gamma, K, G, nu=2.0) -> float:
    """The onset pressure of eq. (air invasion condition) for a lattice's own disorder: the
    smallest ``p`` at which the weakest top-surface cell of ``gamma`` (``(M,)`` or ``(B, M)``)
    is unstable in the all-wet uniaxial state (float; ``nan`` where air never invades)."""
    require_x64()
    gmin = surface_gamma_min(lattice, gamma)
    return float(onset_pressure(float(K), float(G), nu=nu, gamma_min=gmin))


def g_nu(x, nu=2.0):
    """``g_nu(x) = (2/(nu+1))^(1+1/nu) (nu/2) (1 - (1+x)^(-1/nu))``, below eq. (Gamma)."""
    require_x64()
    return (2.0 / (nu + 1.0)) ** (1.0 + 1.0 / nu) * (nu / 2.0) * (1.0 - (1.0 + x) ** (-1.0 / nu))


def gamma_parameter(K, G, dgamma, p=None, nu=2.0):
    """The Griffith-like parameter ``Gamma = K^(1/nu) dgamma / (g_nu(G/K) p^(1+1/nu))``,
    eq. (Gamma). ``p`` defaults to the onset pressure (``gamma_min = 1 - dgamma``)."""
    require_x64()
    if p is None:
        p = onset_pressure(K, G, dgamma, nu)
    return K ** (1.0 / nu) * dgamma / (g_nu(G / K, nu) * p ** (1.0 + 1.0 / nu))


def poisson_ratio(K, G, nu=2.0):
    """Poisson ratio of the isotropic compressed state, Appendix B:
    ``(K' - G')/(K' + G')`` with ``K' = nu(nu+1)K/2 (-U_i)^(nu-1)``, ``G' = G (-U_i)^(nu-1)``."""
    require_x64()
    Kp = 0.5 * nu * (nu + 1.0) * K
    return (Kp - G) / (Kp + G)


def crack_pressure_thick_layer(K, G, H, gamma_inf=1.0, nu=2.0):
    """Smallest cracking pressure of a layer with an initial crack of length ``H`` (Sec. V C):
    ``p = (K^(1/nu) gamma_D(inf) / (g_nu(G/K) H))^(nu/(nu+1))``."""
    require_x64()
    return (K ** (1.0 / nu) * gamma_inf / (g_nu(G / K, nu) * H)) ** (nu / (nu + 1.0))


def uniaxial_displacement(lattice: TriangularLattice, p, K, G, nu=2.0):
    """The all-wet uniaxial state ``u_x(x) = U_a (x - H)``, ``u_y = 0``: ``(N, 2)``.

    It is an exact discrete equilibrium of the lattice energy whenever ``b |U_a| > 1``.
    """
    require_x64()
    x = jnp.asarray(lattice.positions[:, 0])
    ux = U_a(p, K, G, nu) * (x - lattice.H)
    return jnp.stack([ux, jnp.zeros_like(ux)], axis=-1)


def onset_index(K, G, dp, gamma_min, nu=2.0):
    """Grid index ``n`` of the first ``p_n = n dp`` with ``p_n (1 + U_a(p_n)) >= gamma_min``,
    evaluated in float64 NumPy on concrete values (used to start runs)."""
    require_x64()
    p = float(onset_pressure(K, G, nu=nu, gamma_min=gamma_min))
    if not np.isfinite(p):
        return None
    n = max(int(np.floor(p / dp)) - 2, 0)

    def unstable(k):
        pk = k * dp
        return pk * (1.0 + float(U_a(pk, K, G, nu))) - gamma_min >= 0.0

    while not unstable(n):
        n += 1
    while n > 0 and unstable(n - 1):
        n -= 1
    return n
