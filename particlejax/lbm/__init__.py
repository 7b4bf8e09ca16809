"""D2Q9 lattice Boltzmann (seed section 4): BGK/TRT, walls, Zou-He, Guo forcing, Shan-Chen, units.

Quick start::

    from particlejax import lbm
    geo = lbm.make_geometry((66, 66), walls=("left", "right", "bottom"), lid="top")
    state = lbm.init(geo)
    params = lbm.make_params(tau=0.884, wall_velocity=(0.1, 0.0))
    result = lbm.run(state, params, 20000, save_every=1000)
"""

from particlejax.lbm import accuracy, flows, io, lattice, native  # native compiles nothing at import
from particlejax.lbm.units import UnitConverter
from particlejax.lbm.model import (
    TRT_MAGIC_HALFWAY,
    Geometry,
    Params,
    State,
    init,
    kick,
    populations,
    locate_nonfinite,
    macroscopic,
    make_geometry,
    make_params,
    run,
    shan_chen_pressure,
    step,
    tau_from_viscosity,
    viscosity,
)

__all__ = [
    "accuracy",
    "flows",
    "io",
    "lattice",
    "native",
    "UnitConverter",
    "TRT_MAGIC_HALFWAY",
    "Geometry",
    "Params",
    "State",
    "init",
    "kick",
    "populations",
    "locate_nonfinite",
    "macroscopic",
    "make_geometry",
    "make_params",
    "run",
    "shan_chen_pressure",
    "step",
    "tau_from_viscosity",
    "viscosity",
]
