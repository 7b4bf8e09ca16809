"""Discrete element method: discs (2D) and spheres (3D), linear and Hertz-Mindlin contacts.

Typical use::

    from particlejax import dem
    params = dem.LinearContact.create(normal_stiffness=1e5, shear_stiffness=2e4, friction=0.5, gravity=(0, 0, -9.81))
    state = dem.init(position, radius, params, dt=1e-5, walls=dem.box_walls(lo, hi))
    result = particlejax.core.runner.run(dem.step, state, params, 10_000, save_every=100)
"""

from particlejax.dem.params import ContactParams, DEMParams, HertzMindlin, LinearContact, ParallelBond, RollingResistance
from particlejax.dem.state import Bonds, DEMConfig, DEMState, Walls, remap_history
from particlejax.dem.init import box_walls, check_time_step, init, make_walls
from particlejax.dem.step import energy, forces, step
from particlejax.dem.timestep import critical_time_step
from particlejax.dem.bonds import bond_contacts, bond_critical_time_step, bond_table
from particlejax.dem import mesh
from particlejax.dem.mesh import box_mesh, grid_mesh, load_mesh, mesh_wall, polyline_wall, rectangle_polyline, segment_wall

__all__ = [
    "ContactParams",
    "DEMParams",
    "ParallelBond",
    "RollingResistance",
    "Bonds",
    "bond_contacts",
    "bond_critical_time_step",
    "bond_table",
    "HertzMindlin",
    "LinearContact",
    "DEMConfig",
    "DEMState",
    "Walls",
    "remap_history",
    "box_walls",
    "check_time_step",
    "init",
    "make_walls",
    "energy",
    "forces",
    "step",
    "critical_time_step",
    "mesh",
    "box_mesh",
    "grid_mesh",
    "load_mesh",
    "mesh_wall",
    "polyline_wall",
    "rectangle_polyline",
    "segment_wall",
]
