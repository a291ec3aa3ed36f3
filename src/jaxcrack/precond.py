"""Fast inverse of a y-translation-invariant stiffness operator (FFT in y, block solve in x).

The Hessian of ``J~`` at the all-wet uniaxial state (eq. Ua) is invariant under the shift
``j -> j+1`` of the periodic lattice, and couples only neighbouring vertex rows. After a real FFT
along ``y`` it splits into ``ny//2 + 1`` independent block-tridiagonal Hermitian systems (2x2
blocks, one block row per free vertex row) that a block Thomas recursion solves exactly in
``O(nx ny)``. Applying the inverse therefore costs ``O(nx ny log ny)``.

The operator is built from element stiffnesses ``k = dV B^T H_D B``, where ``H_D`` is the Hessian
of ``f~_e`` with respect to the displacement gradient. With one ``H_D`` per (strip, cell type)
the same code gives a *strip-homogenised* operator: the average of the per-cell Hessians over
each strip, which follows a dry layer or a crack as it grows. ``H_D`` is projected onto its
positive semi-definite part first, so the operator is positive definite even where ``J~`` is
not convex.

Used as the initial inverse Hessian of L-BFGS (see :mod:`jaxcrack.relax`); it only shapes the
search path, never the minimiser, so it is wrapped in ``stop_gradient``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .lattice import TriangularLattice
from .mechanics import elastic_density

__all__ = [
    "BlockFactor",
    "gradient_hessian",
    "uniform_gradient_hessian",
    "psd_gradient_hessians",
    "cell_gradient_hessians",
    "strip_average",
    "factorize",
    "apply_inverse",
    "apply_operator",
]


class BlockFactor(NamedTuple):
    """Block-Thomas factors of the per-mode systems: ``Minv (R, nk, 2, 2)``,
    ``C (R, nk, 2, 2)``, ``L (R, nk, 2, 2)`` (sub-diagonal blocks), for ``R = nx-1`` rows."""

    Minv: jax.Array
    C: jax.Array
    L: jax.Array


def gradient_hessian(D, K, G, nu: float, b: float):
    """``H_D[i, a, j, c] = d^2 f~_e / dD_ia dD_jc`` at displacement gradient ``D`` ``(2, 2)``."""

    def f(D):
        tr = D[0, 0] + D[1, 1]
        exy = 0.5 * (D[0, 1] + D[1, 0])
        dev2 = 0.5 * (D[0, 0] - D[1, 1]) ** 2 + 2.0 * exy**2
        return elastic_density(tr, dev2, K, G, nu, b)

    return jax.hessian(f)(D)


def _psd(H):
    """Project ``H (..., 2, 2, 2, 2)`` onto its positive semi-definite part."""
    shp = H.shape
    A = H.reshape(shp[:-4] + (4, 4))
    A = 0.5 * (A + jnp.swapaxes(A, -1, -2))
    w, V = jnp.linalg.eigh(A)
    A = jnp.einsum("...ik,...k,...jk->...ij", V, jnp.maximum(w, 0.0), V)
    return A.reshape(shp)


def uniform_gradient_hessian(lattice: TriangularLattice, p, params):
    """``H_D`` of the uniaxial state at ``p``, tiled to ``(nx-1, 2, 2, 2, 2, 2)``
    (strip, cell type, then the four gradient indices)."""
    from .analytic import U_a

    Ua = U_a(p, params.K, params.G, params.nu)
    D = jnp.zeros((2, 2)).at[0, 0].set(Ua)
    H = _psd(gradient_hessian(D, params.K, params.G, params.nu, params.b))
    return jnp.broadcast_to(H, (lattice.nx - 1, 2) + H.shape)


def psd_gradient_hessians(D, K, G, nu: float, b: float):
    """``H_D`` of :func:`gradient_hessian` projected onto its PSD part, in closed form, for
    displacement gradients ``D (..., 2, 2)``: ``(..., 2, 2, 2, 2)``.

    ``f~_e`` depends on ``D`` through ``tr U`` and ``|U - tr U/2 I|^2`` only (eq. fe). In the
    orthonormal basis of gradient space ``q_a = (I)/sqrt2`` (volume), ``q_n`` (the direction of
    the current deviator in the plane of the two shear modes), ``q_perp`` (the other shear
    mode) and the rotation, the Hessian is block diagonal: a 2x2 block on ``(q_a, q_n)``, the
    eigenvalue ``2 de/d|dev|^2`` on ``q_perp`` and 0 on the rotation. So the projection needs
    one closed-form 2x2 eigen-decomposition per cell instead of a batched 4x4 ``eigh``, which
    took 70 % of the Newton-matrix assembly at 32x32 (3.1 of 4.6 ms on the CPU). Equal to
    ``_psd(gradient_hessian(D))`` up to rounding (tests/test_precond.py).
    """
    r2 = np.sqrt(2.0)
    d00, d01, d10, d11 = D[..., 0, 0], D[..., 0, 1], D[..., 1, 0], D[..., 1, 1]
    tr = d00 + d11
    b1, b2 = (d00 - d11) / r2, (d01 + d10) / r2
    dev2 = b1**2 + b2**2

    def e(v):
        return elastic_density(v[0], v[1], K, G, nu, b)

    v = jnp.stack([tr, dev2], axis=-1).reshape(-1, 2)
    de = jax.vmap(jax.grad(e))(v).reshape(tr.shape + (2,))
    he = jax.vmap(jax.hessian(e))(v).reshape(tr.shape + (2, 2))
    e2, e11, e12, e22 = de[..., 1], he[..., 0, 0], he[..., 0, 1], he[..., 1, 1]
    # sqrt only of positive values, so that derivatives through this stay finite at dev2 = 0
    pos = dev2 > 0
    rs = jnp.sqrt(jnp.where(pos, dev2, 1.0))
    rho = jnp.where(pos, rs, 0.0)
    n1, n2 = jnp.where(pos, b1 / rs, 1.0), jnp.where(pos, b2 / rs, 0.0)
    # The (volume, deviator) block [[a, c], [c, d]] and its projection from the eigenvalues:
    # B+ = l1 P1 + l2 (I - P1) with the projector P1 = (B - l2 I) / (l1 - l2).
    a, c, d = 2.0 * e11, 2.0 * r2 * e12 * rho, 2.0 * e2 + 4.0 * e22 * dev2
    m, h = 0.5 * (a + d), jnp.sqrt((0.5 * (a - d)) ** 2 + c**2)
    l1, l2 = jnp.maximum(m + h, 0.0), jnp.maximum(m - h, 0.0)
    split = h > 0
    hs = jnp.where(split, 2.0 * h, 1.0)
    w = (l1 - l2) / hs  # weight of (B - (m - h) I) in B+
    same = jnp.maximum(m, 0.0)
    aa = jnp.where(split, l2 + w * (a - (m - h)), same)
    dd = jnp.where(split, l2 + w * (d - (m - h)), same)
    ac = jnp.where(split, w * c, 0.0)
    lp = jnp.maximum(2.0 * e2, 0.0)
    z = jnp.zeros_like(tr)
    qa = jnp.stack([z + 1.0, z, z, z + 1.0], axis=-1) / r2
    qn = jnp.stack([n1, n2, n2, -n1], axis=-1) / r2
    qp = jnp.stack([-n2, n1, n1, n2], axis=-1) / r2

    def outer(x, y):
        return x[..., :, None] * y[..., None, :]

    H = (
        aa[..., None, None] * outer(qa, qa)
        + ac[..., None, None] * (outer(qa, qn) + outer(qn, qa))
        + dd[..., None, None] * outer(qn, qn)
        + lp[..., None, None] * outer(qp, qp)
    )
    return H.reshape(tr.shape + (2, 2, 2, 2))


def cell_gradient_hessians(lattice: TriangularLattice, u, params, window: float = 0.0):
    """Per-cell ``H_D`` at displacements ``u (N, 2)``: ``(M, 2, 2, 2, 2)``, PSD-projected
    (:func:`psd_gradient_hessians`).

    ``window > 0`` (static): a cell with ``1 < b tr U < 1 + window`` (expanded just past the
    band of g, no stiffness) takes the ``H_D`` of its state moved back to ``b tr U = 0.999``
    along the volume mode (its deviator kept), the stiffness of a contact about to close
    (:attr:`jaxcrack.RelaxOptions.contact_window`)."""
    from .mechanics import displacement_gradient

    D = displacement_gradient(lattice, u)
    if window > 0:
        tr = D[..., 0, 0] + D[..., 1, 1]
        s = params.b * tr
        shift = jnp.where((s > 1.0) & (s < 1.0 + window), 0.5 * (tr - 0.999 / params.b), 0.0)
        D = D - shift[..., None, None] * jnp.eye(2, dtype=D.dtype)
    return psd_gradient_hessians(D, params.K, params.G, params.nu, params.b)


def strip_average(lattice: TriangularLattice, H_cells, floor):
    """Average per-cell ``H_D`` over each strip and cell type: ``(nx-1, 2, 2, 2, 2, 2)``.

    ``floor`` (an ``H_D`` of a reference state) is blended in with weight 1e-3 so that a strip of
    expanded dry cells (zero stiffness) still gives an invertible operator.
    """
    H = H_cells.reshape((lattice.nx - 1, lattice.ny, 2) + H_cells.shape[1:]).mean(axis=1)
    return H + 1e-3 * floor


def _offsets(lattice: TriangularLattice):
    """Row and column offsets of the 3 vertices of the cells of column 0, per strip parity and
    type: two ``(2, 2, 3)`` int arrays (derived from the lattice tables, not hard-coded)."""
    ny = lattice.ny
    ro = np.zeros((2, 2, 3), dtype=np.int64)
    co = np.zeros((2, 2, 3), dtype=np.int64)
    for par in range(min(2, lattice.nx - 1)):
        for t in range(2):
            cell = lattice.cells[par * 2 * ny + t]
            rows, cols = cell // ny, cell % ny
            cols = np.where(cols > ny // 2, cols - ny, cols)  # unwrap the seam
            ro[par, t] = rows - par
            co[par, t] = cols
    if lattice.nx - 1 == 1:
        ro[1], co[1] = ro[0], co[0]
    return ro, co


def _symbol(lattice: TriangularLattice, H_strip):
    """Diagonal ``(R, nk, 2, 2)`` and upper ``(R, nk, 2, 2)`` blocks of the Fourier symbol."""
    nx, ny = lattice.nx, lattice.ny
    S = nx - 1
    nk = ny // 2 + 1
    B = jnp.asarray(lattice.shape_gradients[:2])  # (type, 3, 2): same for every strip
    # k[s,t,a,i,b,j] = dV sum_{beta,delta} B[t,a,beta] H[s,t,i,beta,j,delta] B[t,b,delta]
    k = lattice.dV * jnp.einsum("tab,stibjd,tcd->staicj", B, H_strip, B)
    ro, co = _offsets(lattice)
    par = np.arange(S) % 2
    wave = 2.0 * np.pi * np.arange(nk) / ny
    diag = jnp.zeros((nx + 1, nk, 2, 2), jnp.complex128)
    upper = jnp.zeros((nx + 1, nk, 2, 2), jnp.complex128)
    strips = np.arange(S)
    for t in range(2):
        for a in range(3):
            for b_ in range(3):
                ra, rb = ro[par, t, a], ro[par, t, b_]  # (S,)
                delta = co[par, t, b_] - co[par, t, a]  # (S,)
                phase = jnp.exp(1j * wave[None, :] * delta[:, None])  # (S, nk)
                blk = k[:, t, a, :, b_, :][:, None] * phase[..., None, None]  # (S, nk, 2, 2)
                rel = rb - ra
                rows = strips + ra
                diag = diag.at[rows].add(jnp.where((rel == 0)[:, None, None, None], blk, 0.0))
                upper = upper.at[rows].add(jnp.where((rel == 1)[:, None, None, None], blk, 0.0))
    # Free rows are 0 .. nx-2; upper[r] couples row r to row r+1 (the last one is unused).
    return diag[: nx - 1], upper[: nx - 1]


def _inv2(A):
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a * d - b * c
    return jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-c, a], -1)], -2) / det[..., None, None]


def factorize(lattice: TriangularLattice, H_strip, ridge: float = 1e-12) -> BlockFactor:
    """Block-Thomas factorisation of the operator with per-strip ``H_D`` ``H_strip``.

    A relative ``ridge`` (times the mean diagonal) keeps the factorisation well defined if a
    mode is (nearly) singular.
    """
    H_strip = lax.stop_gradient(H_strip)
    diag, upper = _symbol(lattice, H_strip)
    scale = jnp.mean(jnp.abs(jnp.trace(diag, axis1=-2, axis2=-1))) / 2.0
    diag = diag + ridge * scale * jnp.eye(2)
    lower = jnp.conj(jnp.swapaxes(upper, -1, -2))  # lower[r] couples row r+1 to row r

    def step(carry, x):
        C_prev, L_prev = carry
        Dr, Ur, Lr = x
        M = Dr - L_prev @ C_prev
        Minv = _inv2(M)
        C = Minv @ Ur
        return (C, Lr), (Minv, C, L_prev)

    nk = diag.shape[1]
    zero = jnp.zeros((nk, 2, 2), jnp.complex128)
    _, (Minv, C, L) = lax.scan(step, (zero, zero), (diag, upper, lower))
    return BlockFactor(Minv, C, L)


def _mv(A, x):
    """Batched 2x2 matrix-vector product ``A (..., 2, 2) @ x (..., 2)``, written out so that
    XLA fuses it into one elementwise loop (a batched dot of 2x2 blocks is far slower)."""
    y0 = A[..., 0, 0] * x[..., 0] + A[..., 0, 1] * x[..., 1]
    y1 = A[..., 1, 0] * x[..., 0] + A[..., 1, 1] * x[..., 1]
    return jnp.stack([y0, y1], axis=-1)


def apply_inverse(lattice: TriangularLattice, factor: BlockFactor, g):
    """Solve ``P x = g`` for a free-vertex vector ``g`` ``(2 N_free,)``; returns ``x``."""
    R, ny = lattice.nx - 1, lattice.ny
    G = jnp.fft.rfft(g.reshape(R, ny, 2), axis=1)  # (R, nk, 2)

    def fwd(d_prev, x):
        Minv, L, b = x
        d = _mv(Minv, b - _mv(L, d_prev))
        return d, d

    nk = G.shape[1]
    _, d = lax.scan(fwd, jnp.zeros((nk, 2), jnp.complex128), (factor.Minv, factor.L, G))

    def bwd(x_next, y):
        C, dr = y
        x = dr - _mv(C, x_next)
        return x, x

    _, X = lax.scan(bwd, jnp.zeros((nk, 2), jnp.complex128), (factor.C, d), reverse=True)
    return jnp.fft.irfft(X, n=ny, axis=1).reshape(-1)


def apply_operator(lattice: TriangularLattice, H_strip, x):
    """``P x`` through the Fourier symbol (for tests of :func:`apply_inverse`)."""
    R, ny = lattice.nx - 1, lattice.ny
    diag, upper = _symbol(lattice, H_strip)
    X = jnp.fft.rfft(x.reshape(R, ny, 2), axis=1)
    Y = jnp.einsum("rkij,rkj->rki", diag, X)
    Y = Y.at[:-1].add(jnp.einsum("rkij,rkj->rki", upper[:-1], X[1:]))
    lower = jnp.conj(jnp.swapaxes(upper[:-1], -1, -2))
    Y = Y.at[1:].add(jnp.einsum("rkij,rkj->rki", lower, X[:-1]))
    return jnp.fft.irfft(Y, n=ny, axis=1).reshape(-1)
