"""jaxcrack: invasion percolation on a deformable triangular lattice in JAX.

Implements S. Kitsunezaki, "Cracking condition of cohesionless porous materials in drying
processes", Phys. Rev. E 87, 052805 (2013). float64 is required: call
``jax.config.update("jax_enable_x64", True)`` before using the package.

The modules and their layers are described in docs/architecture.md; this file only re-exports
the public names.
"""

from . import analytic, calibrate, observables, observation, sensitivity
from ._version import __version__
from .contract import RelaxInfo
from .disorder import random_gamma
from .initial import initial_crack
from .invasion import NonConvergenceError, Runner, simulate, simulate_batch
from .lattice import TriangularLattice
from .mechanics import energy, margins, mechanical_energy, strain, volumetric_strain
from .observables import alpha_prime, c_of_L, delta_x, depth_moments
from .options import (
    DEFAULT_GTOL,
    DEFAULT_SOLVER,
    LINEAR_SOLVERS,
    P_SEARCHES,
    SOLVERS,
    RelaxOptions,
    RunOptions,
)
from .params import Params
from .relaxation import relax
from .results import Events, SimulationResult, Snapshot
from .rundir import load_run, save_run
from .schema import STOP_REASONS

__all__ = [
    "__version__",
    "analytic",
    "observables",
    "sensitivity",
    "observation",
    "calibrate",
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
    "RelaxOptions",
    "RunOptions",
    "SOLVERS",
    "LINEAR_SOLVERS",
    "P_SEARCHES",
    "DEFAULT_GTOL",
    "DEFAULT_SOLVER",
    "simulate",
    "simulate_batch",
    "Runner",
    "initial_crack",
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
