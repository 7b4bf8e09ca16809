"""Bonded biaxial benchmark: particle-steps per second of a 2D disc sample without bonds, with parallel bonds,
and with parallel bonds and the bonded-particle membrane (``dem.membrane``) instead of the lateral walls.

    python benchmarks/dem_bonded_biaxial.py [--n 2000] [--steps 2000] [--repeats 5] [--json PATH]
    taskset -c 0 python benchmarks/dem_bonded_biaxial.py --json benchmarks/results/dem_bonded_biaxial_1core.json

Scene: a dense hexagonal lattice of discs (every neighbour in contact) in a
box of four walls, platens moving inwards (the loading phase of
``examples/biaxial_bonded.py``), linear contact with friction, local damping;
"bonded" adds a parallel bond on every contact (~3 per disc); "membrane" is
the bonded sample with its lateral walls replaced by two bonded membrane
chains (discs of half the radius) under a 5 MPa follower pressure, their ends
moving with the platens (particle-steps count the membrane discs too).  Timing excludes
compilation (one warm-up chunk).  No peer is run: PFC is commercial and
LAMMPS/LIGGGHTS have no Potyondy-Cundall parallel bond in the wheels used here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from particlejax import dem
from particlejax.core.runner import run
from particlejax.dem.generate import hexagonal_lattice


def scene(n: int, case: str):
    bonded = case != "unbonded"
    nx = int(round(math.sqrt(n / 2)))
    ny = int(math.ceil(n / nx))
    radius = 0.5e-3
    spacing = 2 * radius * (1 - 1e-4)
    pos = hexagonal_lattice((nx, ny), spacing)[:n]
    lo = pos.min(0) - radius * (1 - 1e-4)
    hi = pos.max(0) + radius * (1 - 1e-4)
    e_c = 20e9
    contact = dem.LinearContact.create(normal_stiffness=2 * e_c, shear_stiffness=0.8 * e_c, friction=0.5, local_damping=0.7,
                                       gravity=(0.0, 0.0))
    bond = dem.ParallelBond.create(normal_stiffness=e_c / (2 * radius), shear_stiffness=e_c / (5 * radius),
                                   tensile_strength=30e6, shear_strength=60e6)
    params = dem.DEMParams(contact, bond=bond) if bonded else contact
    walls = dem.box_walls(lo, hi)
    density = 2650.0 * 100
    m = density * math.pi * radius**2
    dt = 0.1 * math.sqrt(m / (2 * e_c))
    state = dem.init(pos, radius, contact, dt=dt, density=density, walls=walls, local_damping=True, wall_friction=False,
                     rotation=True)
    v = np.zeros((4, 2))
    v[2, 1], v[3, 1] = 0.05, -0.05
    state = dataclasses.replace(state, walls=dataclasses.replace(state.walls, velocity=jnp.asarray(v, dtype=state.position.dtype)))
    if bonded:
        state = dem.bond_contacts(state, params, gap=1e-6)
    if case == "membrane":
        from particlejax.dem import membrane

        state = membrane.add_membrane(state, params, 5e6)
        state = membrane.set_platen_velocity(state, v[2:])  # the platens are walls 0, 1 now
    return state, params


def prepare(n: int, steps: int, case: str):
    """The scene, warmed up: its first chunk run once, so that the timed runs exclude compilation."""
    state, params = scene(n, case)
    chunk = steps // 4
    t0 = time.perf_counter()
    warm = run(dem.step, state, params, chunk, save_every=chunk, frames_per_chunk=1, keep_frames=False)
    return {"case": case, "initial": state, "warm": warm.state, "params": params, "chunk": chunk,
            "compile_s": time.perf_counter() - t0}


def time_once(prepared, steps: int) -> float:
    """Wall seconds of ``steps`` steps from the warm state (the same work every time)."""
    chunk = prepared["chunk"]
    t0 = time.perf_counter()
    out = run(dem.step, prepared["warm"], prepared["params"], chunk + steps, save_every=chunk, frames_per_chunk=1,
              keep_frames=False)
    jax.block_until_ready(out.state.position)
    return time.perf_counter() - t0


def row(prepared, steps: int, walls: list[float]) -> dict:
    state = prepared["initial"]
    n = state.n_particles
    best = min(walls)
    return {"case": prepared["case"], "bonded": prepared["case"] != "unbonded", "particles": n,
            "membrane_particles": 0 if state.membrane is None else int(state.membrane.node.shape[0]),
            "bonds": 0 if state.bonds is None else state.bonds.count, "steps": steps, "wall_s": best,
            "wall_s_all": walls, "wall_s_median": float(np.median(walls)), "particle_steps_per_s": n * steps / best,
            "first_chunk_incl_compile_s": prepared["compile_s"], "neighbour_slots": int(state.neighbors.idx.shape[1])}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per case, interleaved across the cases; best kept")
    ap.add_argument("--json", default=os.path.join(os.path.dirname(__file__), "results", "dem_bonded_biaxial.json"))
    args = ap.parse_args()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load_before = os.getloadavg()
    cases = [prepare(args.n, args.steps, case) for case in ("unbonded", "bonded", "membrane")]
    walls = {p["case"]: [] for p in cases}
    for _ in range(args.repeats):  # interleaved: a slow spell of the machine hits every case alike
        for p in cases:
            walls[p["case"]].append(time_once(p, args.steps))
    rows = [row(p, args.steps, walls[p["case"]]) for p in cases]
    print(f"bonded biaxial benchmark, {args.n} discs, {args.steps} steps, {cores} core(s), best of {args.repeats} "
          f"interleaved, jax {jax.__version__}")
    print(f"{'case':<10} {'particles':>9} {'bonds':>6} {'best [s]':>9} {'median [s]':>10} {'particle-steps/s':>17}")
    for r in rows:
        print(f"{r['case']:<10} {r['particles']:>9} {r['bonds']:>6} {r['wall_s']:>9.2f} {r['wall_s_median']:>10.2f} "
              f"{r['particle_steps_per_s']:>17.3g}")
    ratio = rows[1]["particle_steps_per_s"] / rows[0]["particle_steps_per_s"]
    ratio_membrane = rows[2]["particle_steps_per_s"] / rows[1]["particle_steps_per_s"]
    print(f"bonded / unbonded speed: {ratio:.2f}; membrane / bonded speed: {ratio_membrane:.2f} (best times)")
    load_after = os.getloadavg()
    print(f"load average (1 min) {load_before[0]:.2f} before, {load_after[0]:.2f} after; no peer code run (see module doc)")
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as fh:
        json.dump({"rows": rows, "bonded_over_unbonded": ratio, "membrane_over_bonded": ratio_membrane, "cores": cores,
                   "repeats": args.repeats, "machine": platform.processor() or platform.machine(), "jax": jax.__version__,
                   "load_average_1min": [load_before[0], load_after[0]]}, fh, indent=2)


if __name__ == "__main__":
    main()
