"""The lattice free energy J~ of eq. (J:elastic:scaled) as pure JAX functions.

Units are the paper's scaled (tilde) units: lengths in cell edges, pressures in ``p_gamma``
(eq. p_gamma), energies in ``v_w p_gamma``, strains divided by ``v_w``.

Everything here is a pure function of arrays; ``jax.jit``, ``jax.grad``, ``jax.vmap`` and
``jax.jvp`` all apply. The lattice is static (hashable); its index tables become constants.
"""

from __future__ import annotations

import jax.numpy as jnp

from .lattice import TriangularLattice
from .params import Params

__all__ = [
    "smoothed_g",
    "elastic_density",
    "displacement_gradient",
    "strain",
    "strain_invariants",
    "volumetric_strain",
    "energy",
    "mechanical_energy",
    "margins",
    "free_to_full",
    "full_to_free",
]


def smoothed_g(x, nu: float, b: float):
    """The C1 regularisation of ``g(x) = (-x)^(nu-1)`` for ``x < 0`` (eq. g:homogenerous).

    With ``s = b x`` and ``t = (s + 1)/2``::

        g = (-x)^(nu-1)                          for s < -1
        g = b^(1-nu) q(t)                        for |s| <= 1
        g = 0                                    for s > 1

    where ``q`` matches value and slope of the power law at ``s = -1`` and vanishes with zero
    slope at ``s = 1``:

    - ``nu <= 2``: the cubic Hermite interpolant ``q = (1-t)^2 (1 + 2(2-nu) t)``;
    - ``nu > 2``: ``q = (1-t)^(2(nu-1))``.

    Both are non-negative and monotone on the band, and both equal ``(1-t)^2 = (bx-1)^2/4`` at
    ``nu = 2``, i.e. ``g = (bx-1)^2/(4b)``: eq. (g:numerical) exactly. ``g`` is C1, not C2.

    Args:
      x: volumetric strain ``tr U`` (any shape).
      nu, b: static Python floats.
    """
    s = b * x
    t = jnp.clip((s + 1.0) / 2.0, 0.0, 1.0)
    if nu <= 2.0:
        q = (1.0 - t) ** 2 * (1.0 + 2.0 * (2.0 - nu) * t)
    else:
        q = (1.0 - t) ** (2.0 * (nu - 1.0))
    band = b ** (1.0 - nu) * q
    # The where keeps the power of a negative base out of the gradient of the other branches.
    neg = jnp.where(s < -1.0, -x, 1.0)
    power = neg if nu == 2.0 else neg ** (nu - 1.0)
    return jnp.where(s < -1.0, power, jnp.where(s > 1.0, 0.0, band))


def displacement_gradient(lattice: TriangularLattice, u):
    """Per-cell displacement gradient ``D[m, alpha, beta] = d u_alpha / d x_beta``.

    Args:
      u: ``(N, 2)`` vertex displacements (components ``(u_x, u_y)``, x the depth).
    Returns:
      ``(M, 2, 2)``.
    """
    uc = u[jnp.asarray(lattice.cells)]  # (M, 3, 2)
    return jnp.einsum("mai,mab->mib", uc, jnp.asarray(lattice.shape_gradients))


def strain(lattice: TriangularLattice, u):
    """Linear strain ``U_m = (D + D^T)/2`` of each cell: ``(M, 2, 2)`` from ``u`` ``(N, 2)``."""
    D = displacement_gradient(lattice, u)
    return 0.5 * (D + jnp.swapaxes(D, -1, -2))


def strain_invariants(lattice: TriangularLattice, u):
    """``(tr U, |U - tr U/2 I|^2)`` per cell, each ``(M,)``."""
    D = displacement_gradient(lattice, u)
    dxx, dxy, dyx, dyy = D[:, 0, 0], D[:, 0, 1], D[:, 1, 0], D[:, 1, 1]
    tr = dxx + dyy
    exy = 0.5 * (dxy + dyx)
    dev2 = 0.5 * (dxx - dyy) ** 2 + 2.0 * exy**2
    return tr, dev2


def volumetric_strain(lattice: TriangularLattice, u):
    """``tr U_m`` per cell, ``(M,)``."""
    return strain_invariants(lattice, u)[0]


def elastic_density(tr, dev2, K, G, nu: float, b: float):
    """``f~_e = g(tr U) [K/2 (tr U)^2 + G |U - tr U/2 I|^2]``, eq. (fe)."""
    return smoothed_g(tr, nu, b) * (0.5 * K * tr**2 + G * dev2)


def mechanical_energy(lattice: TriangularLattice, u, phi, p, params: Params):
    """The u-dependent part of ``J~``: ``sum_m dV [f~_e(U_m) + p tr U_m (1 - phi_m)]``.

    It differs from :func:`energy` by ``sum_m dV [gamma_m phi_m + p (1 - phi_m)]``, which does not
    depend on ``u``; relaxation minimises this form.
    """
    u = jnp.where(jnp.asarray(lattice.fixed_vertices)[:, None], 0.0, u)
    tr, dev2 = strain_invariants(lattice, u)
    fe = elastic_density(tr, dev2, params.K, params.G, params.nu, params.b)
    return lattice.dV * jnp.sum(fe + p * tr * (1.0 - phi))


def energy(lattice: TriangularLattice, u, phi, p, gamma, params: Params):
    """The scaled free energy ``J~`` of eq. (J:elastic:scaled).

    ``J~ = sum_m dV [ f~_e(U_m) + gamma_m phi_m + p (1 + tr U_m)(1 - phi_m) ]``

    Args:
      lattice: the static lattice.
      u: ``(N, 2)`` vertex displacements; rows of fixed (bottom) vertices are ignored (taken as 0).
      phi: ``(M,)`` dryness, 0 wet / 1 dry (float or bool).
      p: scalar scaled negative pore pressure ``p~``.
      gamma: ``(M,)`` drying resistances ``gamma_m``.
      params: :class:`Params` (K, G, nu, b used).
    Returns:
      scalar ``J~`` in units of ``v_w p_gamma``.
    """
    phi = jnp.asarray(phi, dtype=jnp.float64)
    const = lattice.dV * jnp.sum(gamma * phi + p * (1.0 - phi))
    return mechanical_energy(lattice, u, phi, p, params) + const


def margins(lattice: TriangularLattice, u, p, gamma):
    """Flip margins ``s_m = p (1 + tr U_m) - gamma_m`` of eq. (wet/dry rule:elastic), ``(M,)``.

    A wet cell is unstable for ``s_m >= 0``, a dry one for ``s_m < 0``.
    """
    u = jnp.where(jnp.asarray(lattice.fixed_vertices)[:, None], 0.0, u)
    return p * (1.0 + volumetric_strain(lattice, u)) - gamma


def free_to_full(lattice: TriangularLattice, x):
    """Free-vertex vector ``(2 N_free,)`` to ``(N, 2)`` displacements, bottom row zero.

    Free vertices are the first ``(nx-1)*ny`` in vertex order, so this is a concatenation.
    """
    uf = x.reshape(lattice.num_free_vertices, 2)
    return jnp.concatenate([uf, jnp.zeros((lattice.ny, 2), uf.dtype)], axis=0)


def full_to_free(lattice: TriangularLattice, u):
    """``(N, 2)`` displacements to the free-vertex vector ``(2 N_free,)``."""
    return u[: lattice.num_free_vertices].reshape(-1)
