"""jaxcrack: invasion percolation on a deformable triangular lattice in JAX.

Implements S. Kitsunezaki, "Cracking condition of cohesionless porous materials in drying
processes", Phys. Rev. E 87, 052805 (2013). float64 is required: call
``jax.config.update("jax_enable_x64", True)`` before using the package.
"""

__version__ = "0.1.0"

from . import analytic, observables, sensitivity
from .disorder import random_gamma
from .energy import energy, margins, mechanical_energy, strain, volumetric_strain
from .invasion import (
    STOP_REASONS,
    Events,
    NonConvergenceError,
    SimulationResult,
    Snapshot,
    simulate,
    simulate_batch,
)
from .io import load_run, save_run
from .lattice import TriangularLattice
from .observables import alpha_prime, c_of_L, delta_x, depth_moments
from .params import Params
from .relax import SOLVERS, RelaxInfo, relax

__all__ = [
    "__version__",
    "analytic",
    "observables",
    "sensitivity",
    "TriangularLattice",
    "Params",
    "random_gamma",
    "strain",
    "volumetric_strain",
    "energy",
    "mechanical_energy",
    "margins",
    "relax",
    "RelaxInfo",
    "SOLVERS",
    "simulate",
    "simulate_batch",
    "SimulationResult",
    "Events",
    "Snapshot",
    "NonConvergenceError",
    "STOP_REASONS",
    "load_run",
    "save_run",
    "c_of_L",
    "alpha_prime",
    "delta_x",
    "depth_moments",
]
