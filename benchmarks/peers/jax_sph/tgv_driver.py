"""jax-sph 0.1.0 Taylor-Green vortex driver for benchmarks/sph_taylor_green.py (runs in jax-sph's own venv).

jax-sph ships its cases (cases/tgv.py) only in its git repository, not in the wheel, so the case is
written here against the package's ``SimulationSetup`` interface: a periodic unit square, dx = 1/n,
u = -U cos(2 pi x) sin(2 pi y), v = U sin(2 pi x) cos(2 pi y), Re = 100 (dynamic viscosity 0.01,
rho = 1, U = 1), transport velocity on, its default quintic kernel (h = dx) and Tait EOS with
background pressure, float32.  The step is timed like jax-sph's own loop (``si_euler`` advance,
neighbour update inside it, reallocation on overflow); compilation is excluded.

    python tgv_driver.py N STEPS   ->  one JSON line on stdout
"""

import json
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from omegaconf import OmegaConf

from jax_sph import partition
from jax_sph.case_setup import SimulationSetup
from jax_sph.defaults import set_defaults
from jax_sph.integrator import si_euler
from jax_sph.jax_md.partition import Sparse
from jax_sph.solver import WCSPH
from jax_sph.utils import Tag


class TaylorGreen(SimulationSetup):
    def _box_size2D(self, n_walls):
        return np.array([1.0, 1.0])

    def _box_size3D(self, n_walls):
        raise NotImplementedError

    def _init_walls_2d(self):
        pass

    def _init_walls_3d(self):
        pass

    def _init_velocity2D(self, r):
        x, y = r
        return jnp.array([-jnp.cos(2 * jnp.pi * x) * jnp.sin(2 * jnp.pi * y),
                          jnp.sin(2 * jnp.pi * x) * jnp.cos(2 * jnp.pi * y)])

    def _init_velocity3D(self, r):
        raise NotImplementedError

    def _external_acceleration_fn(self, r):
        return jnp.zeros_like(r)

    def _boundary_conditions_fn(self, state):
        return state


def main(n: int, steps: int) -> dict:
    cfg = set_defaults(OmegaConf.create({}))
    cfg.config = "tgv.yaml"
    cfg.dtype = "float32"
    cfg.case.dim = 2
    cfg.case.dx = 1.0 / n
    cfg.case.viscosity = 0.01
    cfg.case.u_ref = 1.0
    cfg.case.pbc = [True, True]
    cfg.solver.tvf = 1.0
    cfg.solver.n_walls = 0
    cfg.eos.p_bg_factor = 0.0
    cfg.nl.backend = "jaxmd_vmap"
    case = TaylorGreen(cfg)
    cfg, box_size, state, g_ext_fn, bc_fn, nw_fn, eos_fn, key, displacement_fn, shift_fn = case.initialize()
    solver = WCSPH(displacement_fn, eos_fn, g_ext_fn, cfg.case.dx, cfg.case.dim, cfg.solver.dt, cfg.case.c_ref,
                   cfg.solver.eta_limiter, cfg.solver.name, cfg.kernel.name, cfg.solver.is_bc_trick,
                   cfg.solver.density_evolution, cfg.solver.artificial_alpha, cfg.solver.free_slip,
                   cfg.solver.density_renormalize, cfg.solver.heat_conduction)
    neighbor_fn = partition.neighbor_list(displacement_fn, box_size, r_cutoff=solver._kernel_fn.cutoff,
                                          backend=cfg.nl.backend, capacity_multiplier=1.25, mask_self=False,
                                          format=Sparse, num_particles_max=state["r"].shape[0],
                                          num_partitions=cfg.nl.num_partitions, pbc=np.array(cfg.case.pbc))
    num_particles = (state["tag"] != Tag.PAD_VALUE).sum()
    neighbors = neighbor_fn.allocate(state["r"], num_particles=num_particles)
    advance = jax.jit(si_euler(cfg.solver.tvf, solver.forward_wrapper(), shift_fn, bc_fn, nw_fn))
    dt = cfg.solver.dt
    t0 = time.perf_counter()
    s, nb = advance(0.0, state, neighbors)
    jax.block_until_ready(s["v"])
    compile_s = time.perf_counter() - t0
    ekin0 = float(0.5 * jnp.sum(state["mass"] * jnp.sum(state["v"] ** 2, -1)))
    reallocations = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        s_new, nb_new = advance(dt, state, neighbors)
        if nb_new.did_buffer_overflow:
            reallocations += 1
            neighbors = neighbor_fn.allocate(state["r"], num_particles=num_particles)
            state, neighbors = advance(dt, state, neighbors)
        else:
            state, neighbors = s_new, nb_new
    jax.block_until_ready(state["v"])
    wall = time.perf_counter() - t0
    ekin = float(0.5 * jnp.sum(state["mass"] * jnp.sum(state["v"] ** 2, -1)))
    t = steps * dt
    decay = -math.log(ekin / ekin0) / t
    nu = cfg.case.viscosity / cfg.case.rho_ref
    return {"particles": int(num_particles), "steps": steps, "dt": dt, "wall_s": wall, "compile_s": compile_s,
            "particle_steps_per_s": int(num_particles) * steps / wall, "reallocations": reallocations,
            "pairs_per_particle": float(neighbors.idx.shape[1]) / int(num_particles),
            "kernel": str(cfg.kernel.name), "decay_rate": decay, "decay_rate_exact": 16 * math.pi**2 * nu,
            "jax": jax.__version__, "dtype": str(state["r"].dtype)}


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]), int(sys.argv[2]))))
