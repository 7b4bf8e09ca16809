"""Weakly compressible smoothed particle hydrodynamics (seed §3, eq. 25-36)."""

from particlejax.sph.kernels import Kernel, get_kernel, KERNELS
from particlejax.sph.model import (
    Config,
    Params,
    State,
    make_params,
    step,
    time_step,
    time_step_limits,
    total_energy,
    total_momentum,
    pressure_of,
    density_of,
    initialise_forces,
)
from particlejax.sph.scene import Scene, lattice

__all__ = [
    "Kernel",
    "get_kernel",
    "KERNELS",
    "Config",
    "Params",
    "State",
    "make_params",
    "step",
    "time_step",
    "time_step_limits",
    "total_energy",
    "total_momentum",
    "pressure_of",
    "density_of",
    "initialise_forces",
    "Scene",
    "lattice",
]
