"""Trust-region Newton-Krylov minimisation with derivative-only acceptance tests.

Each outer iteration solves the trust-region subproblem ``min g.s + s.Hs/2, |s|_M <= Delta``
approximately by preconditioned conjugate gradients (Steihaug-Toint), with ``H`` applied
matrix-free as a Hessian-vector product (``jax.jvp`` of the gradient) and ``M`` the
preconditioner whose inverse is ``hinv``. Directions of negative curvature, which the
non-convex energy has in shear bands (DESIGN.md section 3), are followed to the trust-region
boundary instead of breaking the iteration.

The ratio of actual to predicted decrease uses an energy difference computed from gradients
only, Simpson's rule on ``d/dt J(x + t s) = g(x + t s).s``::

    J(x + s) - J(x) ~ (g(x).s + 4 g(x + s/2).s + g(x + s).s) / 6

so the acceptance test keeps its precision where ``J~`` itself no longer changes above its
rounding error (the floor that stalls function-value line searches near ``max|grad| ~ 1e-7``).

Cost accounting: a Hessian-vector product counts as 2 gradient evaluations.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .linesearch import derivative_line_search

__all__ = [
    "trust_region_newton",
    "projected_newton",
    "element_hessians",
    "cell_free_dofs",
    "sparse_solve",
]


class _CG(NamedTuple):
    s: jax.Array
    r: jax.Array
    d: jax.Array
    rz: jax.Array
    sMs: jax.Array
    sMd: jax.Array
    dMd: jax.Array
    sHs_half: jax.Array  # g.s + s.Hs/2 accumulated (the model value)
    j: jax.Array
    done: jax.Array
    boundary: jax.Array


def _to_boundary(sMs, sMd, dMd, delta):
    disc = jnp.maximum(sMd**2 + dMd * (delta**2 - sMs), 0.0)
    return (-sMd + jnp.sqrt(disc)) / jnp.where(dMd > 0, dMd, 1.0)


def _steihaug(g, hvp, hinv, delta, eta, max_cg):
    """Approximate trust-region step. Returns ``(s, model_decrease, n_hvp, on_boundary)``."""
    z = hinv(g)
    rz0 = jnp.vdot(g, z)
    zero = jnp.zeros((), g.dtype)
    init = _CG(
        s=jnp.zeros_like(g),
        r=g,
        d=-z,
        rz=rz0,
        sMs=zero,
        sMd=zero,
        dMd=rz0,
        sHs_half=zero,
        j=jnp.array(0),
        done=~(rz0 > 0),
        boundary=jnp.array(False),
    )

    def cond(c):
        return (~c.done) & (c.j < max_cg)

    def body(c):
        Hd = hvp(c.d)
        dHd = jnp.vdot(c.d, Hd)
        alpha = c.rz / jnp.where(dHd > 0, dHd, 1.0)
        sMs_next = c.sMs + 2 * alpha * c.sMd + alpha**2 * c.dMd
        hit = (dHd <= 0) | (sMs_next >= delta**2)
        tau = _to_boundary(c.sMs, c.sMd, c.dMd, delta)
        step = jnp.where(hit, tau, alpha)
        s = c.s + step * c.d
        # model m(s) = g.s + s.Hs/2 along s + t d: increment t (r.d) + t^2 dHd/2
        model = c.sHs_half + step * jnp.vdot(c.r, c.d) + 0.5 * step**2 * dHd
        r = c.r + alpha * Hd
        z = hinv(r)
        rz = jnp.vdot(r, z)
        small = jnp.sqrt(jnp.maximum(rz, 0.0)) <= eta * jnp.sqrt(rz0)
        beta = rz / jnp.where(c.rz > 0, c.rz, 1.0)
        d = -z + beta * c.d
        sMd = beta * (c.sMd + alpha * c.dMd)
        dMd = rz + beta**2 * c.dMd
        done = hit | small | ~jnp.isfinite(rz)
        keep = lambda new, old: jnp.where(hit, old, new)  # noqa: E731
        return _CG(
            s=s,
            r=keep(r, c.r),
            d=keep(d, c.d),
            rz=keep(rz, c.rz),
            sMs=jnp.where(hit, delta**2, sMs_next),
            sMd=keep(sMd, c.sMd),
            dMd=keep(dMd, c.dMd),
            sHs_half=model,
            j=c.j + 1,
            done=done,
            boundary=hit,
        )

    c = lax.while_loop(cond, body, init)
    return c.s, -c.sHs_half, c.j, c.boundary


class _TR(NamedTuple):
    x: jax.Array
    g: jax.Array
    delta: jax.Array
    it: jax.Array
    nge: jax.Array
    fails: jax.Array


def trust_region_newton(grad_fn, x0, gtol, maxiter, hinv, *, max_cg: int = 200, g0=None):
    """Minimise from ``x0`` given ``grad_fn`` and a preconditioner ``hinv`` (pure, jit/vmap-safe).

    Args:
      grad_fn: ``x -> dJ/dx`` for 1-D ``x``.
      x0: ``(n,)`` start.
      gtol: stop when ``max|g| <= gtol``.
      maxiter: cap on outer (trust-region) iterations.
      hinv: ``q -> M^{-1} q`` with ``M`` symmetric positive definite.
      max_cg: cap on CG iterations per subproblem.
      g0: the gradient at ``x0`` if already known.
    Returns:
      ``(x, iterations, gradient-equivalent evaluations, max|g|)``.
    """

    def hvp_at(x):
        return lambda v: jax.jvp(grad_fn, (x,), (v,))[1]

    if g0 is None:
        g0 = grad_fn(x0)
        nge0 = 1
    else:
        nge0 = 0
    delta0 = jnp.sqrt(jnp.maximum(jnp.vdot(g0, hinv(g0)), 1e-300))
    init = _TR(x0, g0, delta0, jnp.array(0), jnp.array(nge0), jnp.array(0))

    def cond(c):
        gn = jnp.max(jnp.abs(c.g))
        return (gn > gtol) & jnp.isfinite(gn) & (c.it < maxiter) & (c.fails < 30)

    def body(c):
        gn = jnp.max(jnp.abs(c.g))
        eta = jnp.minimum(0.1, jnp.sqrt(gn / jnp.maximum(jnp.max(jnp.abs(g0)), 1e-300)))
        s, pred, ncg, boundary = _steihaug(c.g, hvp_at(c.x), hinv, c.delta, eta, max_cg)
        g_mid = grad_fn(c.x + 0.5 * s)
        g_new = grad_fn(c.x + s)
        ared = -(jnp.vdot(c.g, s) + 4.0 * jnp.vdot(g_mid, s) + jnp.vdot(g_new, s)) / 6.0
        rho = ared / jnp.where(pred > 0, pred, 1.0)
        ok = (pred > 0) & (rho > 0.05) & jnp.all(jnp.isfinite(g_new))
        delta = jnp.where(
            rho < 0.25, 0.25 * c.delta, jnp.where((rho > 0.75) & boundary, 2.0 * c.delta, c.delta)
        )
        delta = jnp.where(ok, delta, 0.25 * c.delta)
        return _TR(
            x=jnp.where(ok, c.x + s, c.x),
            g=jnp.where(ok, g_new, c.g),
            delta=delta,
            it=c.it + 1,
            nge=c.nge + 2 * ncg + 2,
            fails=jnp.where(ok, 0, c.fails + 1),
        )

    c = lax.while_loop(cond, body, init)
    return c.x, c.it, c.nge, jnp.max(jnp.abs(c.g))


# --------------------------------------------------------------------------------------------
# Projected Newton with sparse direct solves
# --------------------------------------------------------------------------------------------


def cell_free_dofs(lattice):
    """The free dofs of each cell's 6 in the order of :func:`element_hessians`, ``-1`` where a
    dof belongs to a fixed vertex: ``(M, 6)`` int."""
    nf = lattice.num_free_vertices
    dof = np.stack([2 * lattice.cells, 2 * lattice.cells + 1], axis=-1).reshape(-1, 6)
    return np.where(np.repeat(lattice.cells < nf, 2, axis=1), dof, -1)


def _free_dof_pattern(lattice):
    """COO pattern of the assembled free-dof Hessian: per cell the 36 ``(row, col)`` pairs of
    its 6x6 element block, ``-1`` where a dof belongs to a fixed vertex. ``(M, 36)`` each."""
    dof = cell_free_dofs(lattice)
    rows = np.repeat(dof[:, :, None], 6, axis=2).reshape(-1, 36)
    cols = np.repeat(dof[:, None, :], 6, axis=1).reshape(-1, 36)
    return rows, cols


def element_hessians(lattice, H_D):
    """Element stiffness blocks ``k[m] = dV B_m^T H_D[m] B_m`` as ``(M, 6, 6)`` in the dof order
    ``(vertex a, component i)``."""
    B = jnp.asarray(lattice.shape_gradients)
    k = lattice.dV * jnp.einsum("mab,mibjd,mcd->maicj", B, H_D, B)
    return k.reshape(-1, 6, 6)


def _host_solver(lattice):
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    rows, cols = _free_dof_pattern(lattice)
    keep = (rows >= 0) & (cols >= 0)
    r, c = rows[keep], cols[keep]
    n = 2 * lattice.num_free_vertices

    def solve(kdata, g, ridge):
        kdata = np.asarray(kdata)
        A = sp.csc_matrix((kdata.reshape(-1, 36)[keep], (r, c)), shape=(n, n))
        diag = A.diagonal()
        A = A + sp.identity(n, format="csc") * (float(ridge) * max(float(np.mean(diag)), 1e-300))
        return spla.spsolve(A, np.asarray(g)).astype(np.float64)

    return solve


_SOLVER_CACHE: dict = {}


def sparse_solve(lattice, k_elem, g, ridge):
    """Solve ``(K + ridge mean(diag) I) x = g`` on the host (SciPy SuperLU) from element blocks
    ``k_elem (M, 6, 6)``; jit-able through ``jax.pure_callback`` and vmapped sequentially."""
    if lattice not in _SOLVER_CACHE:
        _SOLVER_CACHE[lattice] = _host_solver(lattice)
    fn = _SOLVER_CACHE[lattice]
    out = jax.ShapeDtypeStruct(g.shape, g.dtype)
    return jax.pure_callback(fn, out, k_elem, g, ridge, vmap_method="sequential")


class _PN(NamedTuple):
    x: jax.Array
    g: jax.Array
    it: jax.Array
    nge: jax.Array
    stalled: jax.Array


def projected_newton(
    grad_fn, hess_blocks, lattice, x0, gtol, maxiter, *, ridge=1e-10, g0=None, linear_solve=None
):
    """Newton's method with element-wise PSD-projected Hessians and a derivative-only line search.

    Each iteration assembles the element Hessians of ``f~_e`` projected onto their positive
    semi-definite part (``hess_blocks(x) -> (M, 6, 6)``), solves the sparse SPD system exactly on
    the host (or with ``linear_solve(k, g, ridge)``, which solves the same system with a ridge of
    the same relative size), and searches along the Newton direction with the curvature test of
    :func:`jaxcrack.linesearch.derivative_line_search`; a step is taken only if ``J~``
    decreases along it (measured from gradients by Simpson's rule). If no step is taken the
    iteration stops.
    Where the energy is convex the projection changes nothing and convergence is quadratic;
    where it is not (shear bands), the direction is still
    a descent direction. The relative ``ridge`` regularises the zero-stiffness directions of
    expanded dry cells, where the gradient vanishes too.

    Returns ``(x, iterations, gradient evaluations, max|g|)``; each iteration also costs one
    sparse factorisation.
    """
    if g0 is None:
        g0 = grad_fn(x0)
    if linear_solve is None:

        def linear_solve(k, g, ridge):
            return sparse_solve(lattice, k, g, ridge)

    init = _PN(x0, g0, jnp.array(0), jnp.array(1), jnp.array(False))

    def cond(c):
        gn = jnp.max(jnp.abs(c.g))
        return (gn > gtol) & jnp.isfinite(gn) & (c.it < maxiter) & ~c.stalled

    def body(c):
        k = hess_blocks(c.x)
        d = -linear_solve(k, c.g, jnp.asarray(ridge, c.x.dtype))
        dphi0 = jnp.vdot(c.g, d)
        bad = ~(dphi0 < 0)
        d = jnp.where(bad, -c.g, d)
        dphi0 = jnp.where(bad, -jnp.vdot(c.g, c.g), dphi0)
        a, g_new, nev, ok = derivative_line_search(grad_fn, c.x, d, dphi0, jnp.ones((), c.x.dtype))
        # The curvature test alone also accepts a stationary point past a barrier (a maximum
        # along the line), which long Newton steps can reach where J~ is not convex. Require a
        # decrease of J~, measured from gradients (Simpson's rule on phi'), as in newton-tr.
        g_mid = grad_fn(c.x + 0.5 * a * d)
        drop = a * (dphi0 + 4.0 * jnp.vdot(g_mid, d) + jnp.vdot(g_new, d)) / 6.0
        moved = (a > 0) & (drop < 0) & jnp.all(jnp.isfinite(g_new))
        nev = nev + 1
        return _PN(
            x=jnp.where(moved, c.x + a * d, c.x),
            g=jnp.where(moved, g_new, c.g),
            it=c.it + 1,
            nge=c.nge + nev,
            stalled=~moved,
        )

    c = lax.while_loop(cond, body, init)
    return c.x, c.it, c.nge, jnp.max(jnp.abs(c.g))
