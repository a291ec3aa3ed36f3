"""The exact inverse of the current stiffness: a block-tridiagonal Cholesky factorisation.

The assembled Hessian of ``J~`` over the free vertices couples a vertex row ``i`` only with rows
``i - 1`` and ``i + 1`` (each cell spans two rows), so in the dof order of
:func:`~jaxcrack.mechanics.full_to_free` (row-major, ``2 ny`` dofs per row) it is block
tridiagonal with dense ``(2 ny, 2 ny)`` blocks; the periodic wrap in y stays inside the blocks.
:func:`factorize` assembles it from element blocks ``k (M, 6, 6)`` (those of the current state,
each projected onto its positive semi-definite part, :func:`jaxcrack.solvers.hess_blocks`),
adds a ridge for the zero-stiffness directions of expanded dry cells, and factors it by block
Thomas elimination (dense Cholesky inverses of the blocks); :func:`apply_inverse` solves
with it by matrix-vector products.

Cost: ``(nx - 1)`` dense ``(2 ny)^3`` Cholesky inverses (80x80: about 8e8 flops; the
sub-diagonal blocks are sparse, 7 diagonals of the periodic dof order, so the Schur updates
``L S^{-1} L^T`` cost ``O(7 (2 ny)^2)`` each) and ``6 (nx - 1) (2 ny)^2`` flops per solve (a
third of them one batched product, the rest in two ``lax.scan`` recursions), in pure JAX, so it
runs under ``jit``, ``vmap`` and on a GPU. The all-wet FFT operator of :mod:`jaxcrack.precond`
is exact only for the uniform state; this one is exact for the warm start itself (DESIGN.md
section 3).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import cho_solve

from .lattice import TriangularLattice

__all__ = [
    "BlockCholesky",
    "assemble",
    "factorize",
    "factorize_blocks",
    "apply_inverse",
    "matvec",
    "refined_solve",
    "Corrected",
    "corrected",
    "add_corrections",
    "apply_corrected",
    "CORRECTION_CHUNK",
]


class BlockCholesky(NamedTuple):
    """Block-Thomas factors of the block-tridiagonal operator, as explicit dense blocks so that
    a solve is matrix-vector products only (a factorisation is used for many solves): ``Sinv
    (R, w, w)`` the inverses of the Schur complements ``S_i``, ``G (R - 1, w, w)`` the forward
    multipliers ``L_{i-1} S_{i-1}^{-1}`` (stored for row ``i``), ``H (R - 1, w, w)`` the
    backward ones ``S_i^{-1} L_i^T = G_{i+1}^T``, for ``R = nx - 1`` free rows of ``w = 2 ny``
    dofs. (``H`` is stored, not taken as ``G^T`` in the solve: the matrix-vector products of
    the backward recursion are faster than vector-matrix ones.)"""

    Sinv: jax.Array
    G: jax.Array
    H: jax.Array


def _element_dofs(lattice: TriangularLattice):
    """``(row, col, free)``, each ``(M, 6)``: the block row (vertex row) and the column within
    the block of each element dof ``(2 v, 2 v + 1)`` of the cells' vertices, and whether the
    vertex is free. Both the scatter and the coupling pattern are read from these."""
    w = 2 * lattice.ny
    cells = lattice.cells  # (M, 3)
    dof = np.stack([2 * cells, 2 * cells + 1], axis=-1).reshape(-1, 6)  # global dof ids
    free = np.repeat(cells < lattice.num_free_vertices, 2, axis=1)
    return dof // w, dof % w, free


@functools.lru_cache(maxsize=32)
def _scatter_index(lattice: TriangularLattice) -> np.ndarray:
    """``(M * 36,)`` flat targets of every element entry in the buffer ``[D (R, w, w),
    L (R - 1, w, w)]``; entries of fixed dofs and the upper off-diagonal copies point one past
    the end (dropped)."""
    R, w = lattice.nx - 1, 2 * lattice.ny
    row, col, free = _element_dofs(lattice)
    rp, rq = row[:, :, None], row[:, None, :]
    cp, cq = col[:, :, None], col[:, None, :]
    size_d = R * w * w
    end = size_d + (R - 1) * w * w
    diag = rp * w * w + cp * w + cq
    low = size_d + rq * w * w + cp * w + cq  # row(p) = row(q) + 1: block (rq + 1, rq)
    idx = np.where(rp == rq, diag, np.where(rp == rq + 1, low, end))
    keep = free[:, :, None] & free[:, None, :]
    idx = np.where(keep, idx, end)
    return idx.reshape(-1).astype(np.int64)


@functools.lru_cache(maxsize=32)
def _coupling_columns(lattice: TriangularLattice) -> np.ndarray:
    """``(k, w)``: the column ``(p + o_j) mod w`` of diagonal ``j`` at row ``p`` of every
    sub-diagonal block, for the ``k`` offsets ``o_j`` at which an element couples a dof of row
    ``i + 1`` with one of row ``i`` (7 on this lattice: the periodic wrap in y included)."""
    w = 2 * lattice.ny
    row, col, free = _element_dofs(lattice)
    lower = (row[:, :, None] == row[:, None, :] + 1) & free[:, :, None] & free[:, None, :]
    off = np.broadcast_to((col[:, None, :] - col[:, :, None]) % w, lower.shape)[lower]
    offsets = np.unique(off)
    return (np.arange(w)[None, :] + offsets[:, None]) % w


def assemble(lattice: TriangularLattice, k_elem):
    """``(D (R, w, w), L (R - 1, w, w))``: the diagonal and sub-diagonal blocks of the
    assembled free-dof operator from element blocks ``k_elem (M, 6, 6)``."""
    R, w = lattice.nx - 1, 2 * lattice.ny
    idx = jnp.asarray(_scatter_index(lattice))
    size = R * w * w + (R - 1) * w * w
    buf = jnp.zeros(size, k_elem.dtype).at[idx].add(k_elem.reshape(-1), mode="drop")
    D = buf[: R * w * w].reshape(R, w, w)
    L = buf[R * w * w :].reshape(R - 1, w, w)
    return D, L


def factorize(lattice: TriangularLattice, k_elem, ridge) -> BlockCholesky:
    """Factor ``K + ridge * max_diag * I`` (``K`` assembled from ``k_elem (M, 6, 6)``, PSD)."""
    return factorize_blocks(lattice, *assemble(lattice, k_elem), ridge)


def factorize_blocks(lattice: TriangularLattice, D, L, ridge) -> BlockCholesky:
    """:func:`factorize` from the assembled blocks ``(D, L)`` of :func:`assemble`."""
    w = D.shape[-1]
    eye = jnp.eye(w, dtype=D.dtype)
    dmax = jnp.max(jnp.diagonal(D, axis1=-2, axis2=-1))
    D = D + (ridge * jnp.maximum(dmax, 1e-300)) * eye
    cols = _coupling_columns(lattice)
    # The sub-diagonal blocks by their diagonals, Ld[i, j, p] = L[i][p, cols[j, p]]: the Schur
    # update is then gathers and sums, not two dense (w, w) products (80x80: 181 -> 108 ms).
    Ld = L[:, np.arange(w)[None, :], cols]

    def inverse(S):
        c = jnp.linalg.cholesky(0.5 * (S + S.T))
        return cho_solve((c, True), eye)

    def step(Sinv_prev, xs):
        D_i, Ld_prev = xs
        # G = L_{i-1} S_{i-1}^{-1};  S_i = D_i - G L_{i-1}^T
        G = jnp.einsum("jp,jpm->pm", Ld_prev, Sinv_prev[cols])
        Sinv = inverse(D_i - jnp.einsum("ajq,jq->aq", G[:, cols], Ld_prev))
        return Sinv, (Sinv, G)

    Sinv0 = inverse(D[0])
    _, (Sinv_rest, G) = lax.scan(step, Sinv0, (D[1:], Ld))
    Sinv = jnp.concatenate([Sinv0[None], Sinv_rest])
    return BlockCholesky(Sinv, G, jnp.swapaxes(G, -1, -2))


def apply_inverse(lattice: TriangularLattice, f: BlockCholesky, g):
    """``x = K^{-1} g`` for a free-dof vector ``g (2 N_free,)``."""
    R, w = lattice.nx - 1, 2 * lattice.ny
    b = g.reshape(R, w)

    def fwd(z_prev, xs):
        b_i, G_i = xs
        z = b_i - G_i @ z_prev
        return z, z

    _, zs = lax.scan(fwd, b[0], (b[1:], f.G))
    z = jnp.concatenate([b[:1], zs])
    # S_i^{-1} z_i does not depend on the backward recursion: one batched product instead of
    # one per step of the loop, whose steps on the CPU cost more than their flops (bitwise the
    # same result; the solve took 262 -> 177 us at 32x32 and 4.1 -> 2.2 ms at 80x80, one core).
    y = jnp.einsum("rij,rj->ri", f.Sinv, z)

    def bwd(x_next, xs):
        y_i, H_i = xs
        x = y_i - H_i @ x_next
        return x, x

    _, xs = lax.scan(bwd, y[-1], (y[:-1], f.H), reverse=True)
    return jnp.concatenate([xs, y[-1:]]).reshape(-1)


def matvec(D, L, x):
    """``K x`` for the block-tridiagonal ``K`` of :func:`assemble` (``D (R, w, w)``, ``L (R - 1,
    w, w)`` with ``L[i]`` the block of rows ``i + 1``, columns ``i``) and ``x (R w,)``."""
    R, w = D.shape[0], D.shape[-1]
    xb = x.reshape(R, w)
    y = jnp.einsum("rij,rj->ri", D, xb)
    y = y.at[1:].add(jnp.einsum("rij,rj->ri", L, xb[:-1]))
    y = y.at[:-1].add(jnp.einsum("rji,rj->ri", L, xb[1:]))
    return y.reshape(-1)


def refined_solve(lattice: TriangularLattice, k_elem, g, ridge, factor_ridge, maxiter=30):
    """Solve ``(K + ridge * mean_diag * I) x = g`` (SuperLU's regularisation in
    :func:`jaxcrack.newton.sparse_solve`) by conjugate gradients preconditioned with the
    factorisation of ``K + factor_ridge * max_diag * I``, from that factorisation's solution.

    The factorisation needs the larger ``factor_ridge`` to stay definite in rounding; the CG
    steps remove its bias on the soft modes, where ``x`` would otherwise be too short. The
    preconditioned operator has its spectrum in ``[ridge/factor_ridge, 1]`` roughly, so a few
    dozen steps reach the rounding level. Stops at ``|r| <= 1e-13 |g|`` or ``maxiter`` steps."""
    D, L = assemble(lattice, k_elem)
    f = factorize_blocks(lattice, D, L, factor_ridge)
    shift = ridge * jnp.maximum(jnp.mean(jnp.diagonal(D, axis1=-2, axis2=-1)), 1e-300)

    def A(x):
        return matvec(D, L, x) + shift * x

    def M(r):
        return apply_inverse(lattice, f, r)

    x = M(g)
    r = g - A(x)
    z = M(r)
    tol = 1e-13 * jnp.linalg.norm(g)

    def cond(c):
        x, r, z, d, rz, j = c
        return (jnp.linalg.norm(r) > tol) & (j < maxiter) & (rz > 0)

    def body(c):
        x, r, z, d, rz, j = c
        Ad = A(d)
        alpha = rz / jnp.vdot(d, Ad)
        x = x + alpha * d
        r = r - alpha * Ad
        z = M(r)
        rz_new = jnp.vdot(r, z)
        d = z + (rz_new / jnp.where(rz > 0, rz, 1.0)) * d
        return x, r, z, d, rz_new, j + 1

    rz = jnp.vdot(r, z)
    x, *_ = lax.while_loop(cond, body, (x, r, z, z, rz, jnp.array(0)))
    return x


# Slots of a Corrected operator are applied in chunks of this many; its capacity is a multiple.
CORRECTION_CHUNK = 12


class Corrected(NamedTuple):
    """A factorisation of ``K0`` with up to ``R`` signed rank-one corrections,
    ``K = K0 + sum_r sigma_r u_r u_r^T`` (``sigma_r = +-1``), inverted by the Woodbury
    identity::

        K^{-1} q = K0^{-1} q - W^T (diag(sigma) + U^T W^T)^{-1} W q,   W[r] = K0^{-1} u_r

    factor: the :class:`BlockCholesky` of ``K0``; W ``(R, n)``; uval, uidx ``(R, 6)``: each
    ``u_r`` by its values on at most 6 free dofs (index ``n``: none, so an empty slot is
    ``u_r = 0`` and leaves ``sigma_r = 1`` in the capacitance matrix); sign ``(R,)``; cinv
    ``(R, R)``: the inverse of the capacitance matrix; used: slots filled. Every shape is fixed
    by ``R``, so adding corrections never retraces. The caller keeps ``K`` positive definite
    (here: the corrections replace element blocks of ``K0`` by other PSD blocks)."""

    factor: BlockCholesky
    W: jax.Array
    uval: jax.Array
    uidx: jax.Array
    sign: jax.Array
    cinv: jax.Array
    used: jax.Array


def corrected(factor: BlockCholesky, n: int, capacity: int) -> Corrected:
    """``factor`` with ``capacity`` empty correction slots (``n``: the number of free dofs),
    rounded up to a multiple of :data:`CORRECTION_CHUNK`."""
    dt = factor.Sinv.dtype
    capacity = -(-capacity // CORRECTION_CHUNK) * CORRECTION_CHUNK
    return Corrected(
        factor,
        jnp.zeros((capacity, n), dt),
        jnp.zeros((capacity, 6), dt),
        jnp.full((capacity, 6), n, jnp.int32),
        jnp.ones((capacity,), dt),
        jnp.eye(capacity, dtype=dt),
        jnp.zeros((), jnp.int32),
    )


def add_corrections(
    lattice: TriangularLattice, c: Corrected, uval, uidx, sign, active
) -> Corrected:
    """Add the rank-one terms ``sign (k,)``, ``uval, uidx (k, 6)`` where ``active (k,)`` into
    the next free slots; the caller keeps ``used + sum(active) <= R``. Costs ``k`` solves with
    ``K0``, batched into one pass over the factors (the solve is memory bound, so ``k`` columns
    cost about one)."""
    R, n = c.W.shape
    uval = jnp.where(active[:, None], uval, 0.0)
    uidx = jnp.where(active[:, None], uidx, n)
    slot = c.used + jnp.cumsum(active).astype(c.used.dtype) - 1
    slot = jnp.where(active, slot, R)  # out of range: dropped
    dense = jnp.zeros((uval.shape[0], n), uval.dtype)
    dense = dense.at[jnp.arange(uval.shape[0])[:, None], uidx].add(uval, mode="drop")
    Wk = jax.vmap(lambda v: apply_inverse(lattice, c.factor, v))(dense)
    W = c.W.at[slot].set(Wk, mode="drop")
    uv = c.uval.at[slot].set(uval, mode="drop")
    ui = c.uidx.at[slot].set(uidx, mode="drop")
    sg = c.sign.at[slot].set(jnp.where(active, sign, 1.0), mode="drop")
    # (U^T W^T)[r, s] = u_r . W[s]: gather W's columns at u_r's dofs
    Wpad = jnp.concatenate([W, jnp.zeros((R, 1), W.dtype)], axis=1)
    UW = jnp.einsum("rj,srj->rs", uv, Wpad[:, ui])
    cap = jnp.diag(sg) + 0.5 * (UW + UW.T)
    used = c.used + jnp.sum(active).astype(c.used.dtype)
    return Corrected(c.factor, W, uv, ui, sg, jnp.linalg.inv(cap), used)


def apply_corrected(lattice: TriangularLattice, c: Corrected, q):
    """``K^{-1} q`` for the corrected operator of :class:`Corrected`. The Woodbury products
    run over the filled slots only, :data:`CORRECTION_CHUNK` at a time (at 80x80 one ``(96,
    n)`` product reads 10 MB, a third of the solve's own traffic, even with no slot filled)."""
    R, n = c.W.shape
    y = apply_inverse(lattice, c.factor, q)
    chunks = (c.used + CORRECTION_CHUNK - 1) // CORRECTION_CHUNK

    def rows(i):
        return lax.dynamic_slice_in_dim(c.W, i * CORRECTION_CHUNK, CORRECTION_CHUNK, 0)

    def project(i, t):
        return lax.dynamic_update_slice_in_dim(t, rows(i) @ q, i * CORRECTION_CHUNK, 0)

    z = c.cinv @ lax.fori_loop(0, chunks, project, jnp.zeros(R, q.dtype))

    def lift(i, acc):
        return acc + rows(i).T @ lax.dynamic_slice_in_dim(z, i * CORRECTION_CHUNK, CORRECTION_CHUNK)

    return y - lax.fori_loop(0, chunks, lift, jnp.zeros(n, q.dtype))
