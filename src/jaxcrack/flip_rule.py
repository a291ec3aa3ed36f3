"""The flip rule (P3, eq. wet/dry rule:elastic): which interface cell is unstable, and which flips.

A wet interface cell is a wet cell sharing an edge with a dry cell or with the top surface; a
dry interface cell is a dry cell sharing an edge with a wet cell. With the margin
``s_m = p (1 + tr U_m) - gamma_m`` (:func:`~jaxcrack.mechanics.margins`), a wet one is unstable
for ``s_m >= 0`` and a dry one for ``s_m < 0``; the most unstable cell (largest ``|s_m|``) flips.
"""

from __future__ import annotations

import jax.numpy as jnp

from .lattice import TriangularLattice
from .mechanics import margins

__all__ = ["interface_masks", "unstable_cells", "most_unstable"]


def interface_masks(lattice: TriangularLattice, phi):
    """``(wet_interface, dry_interface)``, each ``(M,)`` bool.

    Wet interface: wet and sharing an edge with a dry cell or with the top surface.
    Dry interface: dry and sharing an edge with a wet cell. Bottom edges have no neighbour
    (the bottom reflects phi).
    """
    nbr = jnp.asarray(lattice.neighbors)
    has = jnp.asarray(lattice.neighbor_mask)
    dry = phi > 0.5
    nbr_dry = jnp.any(has & dry[jnp.maximum(nbr, 0)], axis=1)
    nbr_wet = jnp.any(has & ~dry[jnp.maximum(nbr, 0)], axis=1)
    wet_if = ~dry & (jnp.asarray(lattice.top_cells) | nbr_dry)
    dry_if = dry & nbr_wet
    return wet_if, dry_if


def unstable_cells(lattice: TriangularLattice, u, phi, p, gamma):
    """``(unstable, s)``, each ``(M,)``: the interface cells that are unstable (a wet one for
    ``s_m >= 0``, a dry one for ``s_m < 0``) and the margins ``s_m``."""
    s = margins(lattice, u, p, gamma)
    wet_if, dry_if = interface_masks(lattice, phi)
    return (wet_if & (s >= 0)) | (dry_if & (s < 0)), s


def most_unstable(lattice: TriangularLattice, u, phi, p, gamma):
    """The flip candidate: ``(any_unstable, cell, margin)``.

    Among unstable interface cells, the one with the largest ``|s_m|`` (lowest index on ties).
    """
    unstable, s = unstable_cells(lattice, u, phi, p, gamma)
    score = jnp.where(unstable, jnp.abs(s), -1.0)
    m = jnp.argmax(score)
    return score[m] >= 0, m, s[m]
