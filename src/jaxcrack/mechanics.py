"""The lattice free energy J~ of eq. (J:elastic:scaled) as pure JAX functions.

Units are the paper's scaled (tilde) units: lengths in cell edges, pressures in ``p_gamma``
(eq. p_gamma), energies in ``v_w p_gamma``, strains divided by ``v_w``.

Everything here is a pure function of arrays; ``jax.jit``, ``jax.grad``, ``jax.vmap`` and
``jax.jvp`` all apply. The lattice is static (hashable); its index tables become constants.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from ._checks import require_x64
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
    "mechanical_energy_autodiff",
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
    require_x64()
    # One implementation of the branches; the unused slope is dead code under jit.
    return _g_and_slope(x, nu, b)[0]


def displacement_gradient(lattice: TriangularLattice, u):
    """Per-cell displacement gradient ``D[m, alpha, beta] = d u_alpha / d x_beta``.

    Args:
      u: ``(N, 2)`` vertex displacements (components ``(u_x, u_y)``, x the depth).
    Returns:
      ``(M, 2, 2)``.
    """
    require_x64()
    uc = u[jnp.asarray(lattice.cells)]  # (M, 3, 2)
    return jnp.einsum("mai,mab->mib", uc, jnp.asarray(lattice.shape_gradients))


def strain(lattice: TriangularLattice, u):
    """Linear strain ``U_m = (D + D^T)/2`` of each cell: ``(M, 2, 2)`` from ``u`` ``(N, 2)``."""
    require_x64()
    D = displacement_gradient(lattice, u)
    return 0.5 * (D + jnp.swapaxes(D, -1, -2))


def strain_invariants(lattice: TriangularLattice, u):
    """``(tr U, |U - tr U/2 I|^2)`` per cell, each ``(M,)``."""
    require_x64()
    D = displacement_gradient(lattice, u)
    dxx, dxy, dyx, dyy = D[:, 0, 0], D[:, 0, 1], D[:, 1, 0], D[:, 1, 1]
    tr = dxx + dyy
    exy = 0.5 * (dxy + dyx)
    dev2 = 0.5 * (dxx - dyy) ** 2 + 2.0 * exy**2
    return tr, dev2


def volumetric_strain(lattice: TriangularLattice, u):
    """``tr U_m`` per cell, ``(M,)``."""
    require_x64()
    return strain_invariants(lattice, u)[0]


def elastic_density(tr, dev2, K, G, nu: float, b: float):
    """``f~_e = g(tr U) [K/2 (tr U)^2 + G |U - tr U/2 I|^2]``, eq. (fe)."""
    require_x64()
    return smoothed_g(tr, nu, b) * (0.5 * K * tr**2 + G * dev2)


def mechanical_energy(lattice: TriangularLattice, u, phi, p, params: Params):
    """The u-dependent part of ``J~``: ``sum_m dV [f~_e(U_m) + p tr U_m (1 - phi_m)]``.

    It differs from :func:`energy` by ``sum_m dV [gamma_m phi_m + p (1 - phi_m)]``, which does not
    depend on ``u``; relaxation minimises this form.

    Differentiable in ``u``, ``phi``, ``p``, ``K`` and ``G`` to any order (``jax.grad``,
    ``jax.jvp``, ``jax.hessian``, ``jax.vmap``). Custom JVPs (for speed on CPU, see the energy
    section of docs/benchmarks.md and scripts/bench_energy.py) give

    - the value from six scalar int32 gathers of the x and y corner displacements and the two
      shape-gradient patterns (down/up cells) as constants;
    - the gradient in ``u`` from written-out corner forces, assembled by a *gather* over
      :attr:`TriangularLattice.vertex_corners` instead of the scatter-add of plain autodiff;
    - second derivatives (``jax.jvp`` of the gradient, ``jax.hessian``) by plain autodiff of
      the gather form, as before.

    Values equal those of plain autodiff (``mechanical_energy_autodiff``) up to rounding
    (tests/test_energy.py: 1e-13 relative for value and gradient, 1e-12 for second
    derivatives).
    """
    require_x64()
    u = jnp.where(jnp.asarray(lattice.fixed_vertices)[:, None], 0.0, u)
    dt = u.dtype
    phi = jnp.asarray(phi)
    phi = (
        phi.astype(jnp.promote_types(phi.dtype, dt))
        if jnp.issubdtype(phi.dtype, jnp.floating)
        else phi.astype(dt)
    )
    p, K, G = (jnp.asarray(a, dt) for a in (p, params.K, params.G))
    return _mech(lattice, params.nu, params.b, u, phi, p, K, G)


_ROW = math.sqrt(3.0) / 2.0


def _corners(lattice: TriangularLattice, u):
    """The corner displacements ``(ax, bx, cx, ay, by, cy)``, each ``(M,)``.

    Six 1-D scalar gathers with int32 tables: XLA:CPU gathers scalars several times faster than
    the 2-vectors of ``u[cells]``, and 1-D operands keep the per-cell arithmetic free of
    reshapes and pads (scripts/bench_energy.py).
    """
    idx = [jnp.asarray(np.ascontiguousarray(lattice.cells[:, a]), jnp.int32) for a in range(3)]
    ux, uy = u[:, 0], u[:, 1]
    return tuple(ux[i] for i in idx) + tuple(uy[i] for i in idx)


def _corner_gradient(ax, bx, cx, ay, by, cy):
    """``(dxx, dxy, dyx, dyy, sgn)``: the displacement gradient ``d u_alpha / d x_beta`` of
    each cell from its corner displacements (each ``(M,)``), and the per-cell sign
    ``sgn = +-1/(sqrt(3)/2)`` of the x-derivative (``+`` for down cells, even ``m``)."""
    m = jax.lax.iota(jnp.int32, ax.shape[-1])
    sgn = jnp.where(m % 2 == 0, 1.0 / _ROW, -1.0 / _ROW).astype(ax.dtype)
    dxx = sgn * (cx - 0.5 * (ax + bx))
    dyx = sgn * (cy - 0.5 * (ay + by))
    return dxx, bx - ax, dyx, by - ay, sgn


def _corner_invariants(ax, bx, cx, ay, by, cy):
    """``(tr U, |dev U|^2)``, each ``(M,)``, from the corner displacements (each ``(M,)``).

    Every cell's corners ``(a, b, c)`` sit at ``(0, 0), (0, 1), (+-sqrt(3)/2, 1/2)`` relative to
    ``a`` (``+`` for down cells, even ``m``; ``-`` for up cells), so the displacement gradient is
    ``du/dy = u_b - u_a`` and ``du/dx = +-(u_c - (u_a + u_b)/2) / (sqrt(3)/2)`` with no
    per-cell shape-gradient table (test_energy checks it against ``shape_gradients``).
    """
    dxx, dxy, dyx, dyy, _ = _corner_gradient(ax, bx, cx, ay, by, cy)
    tr = dxx + dyy
    exy = 0.5 * (dxy + dyx)
    dev2 = 0.5 * (dxx - dyy) ** 2 + 2.0 * exy**2
    return tr, dev2


def _cell_sum(dV, nu, b, corners, phi, p, K, G):
    tr, dev2 = _corner_invariants(*corners)
    fe = elastic_density(tr, dev2, K, G, nu, b)
    return dV * jnp.sum(fe + p * tr * (1.0 - phi))


def _assemble(lattice: TriangularLattice, forces):
    """Vertex forces ``(N, 2)`` from the corner forces ``(fax, fbx, fcx, fay, fby, fcy)``.

    The transpose of :func:`_corners` as a gather over ``vertex_corners`` (padding points at an
    appended zero) and six explicit adds, so no scatter-add.
    """
    idx = jnp.asarray(lattice.vertex_corners)
    zero = jnp.zeros((1,), forces[0].dtype)

    def one(fa, fb, fc):
        g = jnp.concatenate([fa, fb, fc, zero])[idx]
        return ((g[:, 0] + g[:, 1]) + (g[:, 2] + g[:, 3])) + (g[:, 4] + g[:, 5])

    return jnp.stack([one(*forces[:3]), one(*forces[3:])], axis=-1)


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _mech(lattice, nu, b, u, phi, p, K, G):
    return _cell_sum(lattice.dV, nu, b, _corners(lattice, u), phi, p, K, G)


def _g_and_slope(x, nu: float, b: float):
    """:func:`smoothed_g` and its derivative ``g'(x)``, written out (the branches of its
    docstring)."""
    s = b * x
    t = jnp.clip((s + 1.0) / 2.0, 0.0, 1.0)
    w = 1.0 - t
    if nu <= 2.0:
        c = 2.0 * (2.0 - nu)
        q = w**2 * (1.0 + c * t)
        dq = w * (c * w - 2.0 * (1.0 + c * t))
    else:
        k = 2.0 * (nu - 1.0)
        q = w**k
        dq = -k * w ** (k - 1.0)
    scale = b ** (1.0 - nu)
    band, dband = scale * q, scale * (0.5 * b) * dq
    # The where keeps the power of a negative base out of the gradient of the other branches.
    neg = jnp.where(s < -1.0, -x, 1.0)
    if nu == 2.0:
        power, dpower = neg, -1.0
    else:
        power, dpower = neg ** (nu - 1.0), -(nu - 1.0) * neg ** (nu - 2.0)
    g = jnp.where(s < -1.0, power, jnp.where(s > 1.0, 0.0, band))
    dg = jnp.where(s < -1.0, dpower, jnp.where(s > 1.0, 0.0, dband))
    return g, dg


def _corner_forces(dV, nu, b, corners, phi, p, K, G):
    """``d/d corners`` of :func:`_cell_sum`: six ``(M,)`` arrays, written out.

    With ``e = dV [g(tr) W + p tr (1 - phi)]``, ``W = K/2 tr^2 + G |dev U|^2``, the stress is
    ``de/dD = e_tr I + e_dev (D - tr/2 I)`` symmetrised, ``e_tr = dV (g' W + g K tr + p(1-phi))``,
    ``e_dev = dV g G``; the corner forces follow from the two shape-gradient patterns. Short
    per-cell expressions matter: XLA:CPU evaluates them once per corner.
    """
    dxx, dxy, dyx, dyy, sgn = _corner_gradient(*corners)
    tr = dxx + dyy
    d = dxx - dyy
    exy2 = dxy + dyx  # 2 exy
    g, dg = _g_and_slope(tr, nu, b)
    W = 0.5 * K * tr**2 + G * (0.5 * d**2 + 0.5 * exy2**2)
    e_tr = dV * (dg * W + g * K * tr + p * (1.0 - phi))
    e_dev = dV * G * g
    s1 = sgn * (e_tr + e_dev * d)  # sgn * d e / d dxx
    s3 = sgn * (e_dev * exy2)  # sgn * d e / d dyx
    sxy = e_dev * exy2  # d e / d dxy
    syy = e_tr - e_dev * d  # d e / d dyy
    return (-0.5 * s1 - sxy, -0.5 * s1 + sxy, s1, -0.5 * s3 - syy, -0.5 * s3 + syy, s3)


@partial(_mech.defjvp, symbolic_zeros=True)
def _mech_jvp(lattice, nu, b, primals, tangents):
    u, *rest = primals
    du, *drest = tangents
    corners = _corners(lattice, u)
    cell = partial(_cell_sum, lattice.dV, nu, b, corners)
    val = cell(*rest)
    out = jnp.zeros_like(val)
    if type(du) is not SymbolicZero:
        out = out + jnp.vdot(_grad_u(lattice, nu, b, u, *rest), du)
    if any(type(t) is not SymbolicZero for t in drest):
        # phi, p, K, G enter elementwise: plain autodiff at fixed corners.
        drest = [
            jnp.zeros_like(x) if type(t) is SymbolicZero else t
            for x, t in zip(rest, drest, strict=True)
        ]
        out = out + jax.jvp(cell, tuple(rest), tuple(drest))[1]
    return val, out


@partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def _grad_u(lattice, nu, b, u, phi, p, K, G):
    """``d _mech / d u`` ``(N, 2)``: written-out corner forces assembled by gathers over
    ``vertex_corners``, so reverse mode never transposes the cell gather into a scatter-add."""
    corners = _corners(lattice, u)
    return _assemble(lattice, _corner_forces(lattice.dV, nu, b, corners, phi, p, K, G))


def _autodiff_sum(lattice, nu, b, u, phi, p, K, G):
    tr, dev2 = strain_invariants(lattice, u)
    return lattice.dV * jnp.sum(elastic_density(tr, dev2, K, G, nu, b) + p * tr * (1.0 - phi))


@partial(_grad_u.defjvp, symbolic_zeros=True)
def _grad_u_jvp(lattice, nu, b, primals, tangents):
    # Second derivatives (Hessian-vector products, d grad / d(p, K, G)) by forward-over-reverse
    # autodiff of the plain gather form: measured faster on CPU than differentiating the
    # written-out forces above, whose long per-corner expressions XLA repeats per corner.
    out = _grad_u(lattice, nu, b, *primals)
    live = [i for i, t in enumerate(tangents) if type(t) is not SymbolicZero]
    if not live:
        return out, jnp.zeros_like(out)

    def ref(*xs):
        args = list(primals)
        for i, x in zip(live, xs, strict=True):
            args[i] = x
        return jax.grad(_autodiff_sum, argnums=3)(lattice, nu, b, *args)

    _, t = jax.jvp(ref, tuple(primals[i] for i in live), tuple(tangents[i] for i in live))
    return out, t


def mechanical_energy_autodiff(lattice: TriangularLattice, u, phi, p, params: Params):
    """Reference: :func:`mechanical_energy` by plain autodiff of the ``(M, 3)`` gather.

    The implementation before the custom JVP; tests and scripts/bench_energy.py compare with it.
    """
    require_x64()
    u = jnp.where(jnp.asarray(lattice.fixed_vertices)[:, None], 0.0, u)
    tr, dev2 = strain_invariants(lattice, u)
    fe = elastic_density(tr, dev2, params.K, params.G, params.nu, params.b)
    return lattice.dV * jnp.sum(fe + p * tr * (1.0 - phi))


def _check_shape(name, x, shapes) -> None:
    """``ValueError`` unless ``x`` has one of ``shapes`` (shapes are static, also when traced)."""
    shape = tuple(jnp.shape(x))
    if shape not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise ValueError(f"{name} must have shape {want}, got {shape}")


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
    require_x64()
    _check_shape("u", u, [(lattice.num_vertices, 2)])
    _check_shape("phi", phi, [(lattice.num_cells,)])
    _check_shape("gamma", gamma, [(lattice.num_cells,), ()])
    phi = jnp.asarray(phi, dtype=jnp.float64)
    const = lattice.dV * jnp.sum(gamma * phi + p * (1.0 - phi))
    return mechanical_energy(lattice, u, phi, p, params) + const


def margins(lattice: TriangularLattice, u, p, gamma):
    """Flip margins ``s_m = p (1 + tr U_m) - gamma_m`` of eq. (wet/dry rule:elastic), ``(M,)``.

    A wet cell is unstable for ``s_m >= 0``, a dry one for ``s_m < 0``.
    """
    require_x64()
    u = jnp.where(jnp.asarray(lattice.fixed_vertices)[:, None], 0.0, u)
    return p * (1.0 + volumetric_strain(lattice, u)) - gamma


def free_to_full(lattice: TriangularLattice, x):
    """Free-vertex vector ``(2 N_free,)`` to ``(N, 2)`` displacements, bottom row zero.

    Free vertices are the first ``(nx-1)*ny`` in vertex order, so this is a concatenation.
    """
    require_x64()
    uf = x.reshape(lattice.num_free_vertices, 2)
    return jnp.concatenate([uf, jnp.zeros((lattice.ny, 2), uf.dtype)], axis=0)


def full_to_free(lattice: TriangularLattice, u):
    """``(N, 2)`` displacements to the free-vertex vector ``(2 N_free,)``."""
    require_x64()
    return u[: lattice.num_free_vertices].reshape(-1)
