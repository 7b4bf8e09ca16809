"""A pour of rigid clumps (bent three-sphere trimers and two-sphere dimers, two clump templates in one
sample) onto a triangle-mesh floor (PFC-style clumps, ``particlejax.dem.clumps``).

    python examples/clump_pour.py --quick     # 27 clumps
    python examples/clump_pour.py             # 125 clumps

Clumps start on a lattice with random orientations above a V-shaped trough
(a triangle mesh, ``mesh.mesh_wall``: two faces inclined at ``--trough``
degrees meeting along y, each split into a grid of triangles) between four
plane side walls, fall under gravity, collide and settle in the valley
(linear contacts with friction and damping, PFC local damping on the
bodies).  Written: an H5MD trajectory (pebble positions and radii; clump
centres, velocities and quaternions as observables) and PNG figures (side
view coloured by clump with the trough's profile, kinetic energy vs time).
"""

from __future__ import annotations

import argparse
import math
import os
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from particlejax import dem
from particlejax.core.io import H5MDWriter
from particlejax.core.runner import run
from particlejax.dem import clumps, mesh


def random_quaternions(n, rng):
    """Uniform random rotations (Shoemake 1992)."""
    u1, u2, u3 = rng.random((3, n))
    return np.stack([np.sqrt(1 - u1) * np.sin(2 * np.pi * u2), np.sqrt(1 - u1) * np.cos(2 * np.pi * u2),
                     np.sqrt(u1) * np.sin(2 * np.pi * u3), np.sqrt(u1) * np.cos(2 * np.pi * u3)], axis=1)


def trough_mesh(side, slope, cells=6):
    """Two faces z = slope |x - side/2| over [0, side]^2 meeting along x = side/2, as cells x cells quads per face
    (two triangles each); shared vertices along the valley and between the quads."""
    x = np.linspace(0.0, side, 2 * cells + 1)
    y = np.linspace(0.0, side, cells + 1)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    zz = slope * np.abs(xx - 0.5 * side)
    vertices = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
    ny = len(y)
    tris = []
    for i in range(len(x) - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            tris += [[a, b, c], [a, c, d]]
    return mesh.mesh_wall(vertices, np.array(tris), name="trough")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--per-side", type=int, default=5, help="clumps per side of the starting lattice")
    ap.add_argument("--time", type=float, default=1.2, help="simulated time [s]")
    ap.add_argument("--trough", type=float, default=12.0, help="inclination of the trough's faces [degrees]")
    ap.add_argument("--out-dir", default="clump_pour_out")
    args = ap.parse_args(argv)
    if args.quick:
        args.per_side, args.time = 3, 0.8
    os.makedirs(args.out_dir, exist_ok=True)
    r = 0.01  # pebble radius [m]
    trimer = np.array([[-1.2 * r, 0.0, 0.0], [0.0, 0.0, 0.0], [0.9 * r, 0.9 * r, 0.0]])  # overlapping, bent
    dimer = np.array([[-0.6 * r, 0.0, 0.0], [0.6 * r, 0.0, 0.0]])  # overlapping, straight
    spacing = 5.0 * r
    n = args.per_side
    side = n * spacing
    grid = (np.arange(n) + 0.5) * spacing
    centres = np.array([[x, y, 0.1 + z] for z in grid for y in grid for x in grid])
    rng = np.random.default_rng(1)
    quats = random_quaternions(len(centres), rng)
    kind = np.arange(len(centres)) % 2  # alternate: template 0 = trimer, 1 = dimer
    contact = dem.LinearContact.create(normal_stiffness=2e4, shear_stiffness=1e4, friction=0.5, normal_damping=0.3,
                                       local_damping=0.1, gravity=(0.0, 0.0, -9.81))
    slope = math.tan(math.radians(args.trough))
    rim = 0.5 * side * slope  # trough height at the side walls
    height = 0.1 + side + 2 * r + rim
    centres[:, 2] += rim
    floor = trough_mesh(side, slope, cells=2 * n)
    # four plane side walls and a lid; the floor is the mesh
    walls = dem.make_walls([[0, 0, 0], [side, 0, 0], [0, 0, 0], [0, side, 0], [0, 0, height]],
                           [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, -1]])
    dt = 5e-5
    state = clumps.init_clumps(centres, [trimer, dimer], r, contact, dt=dt, density=2500.0, orientation=quats,
                               template=kind, walls=walls, meshes=floor, local_damping=True, box=[side, side, height],
                               origin=[0.0, 0.0, 0.0])
    print(f"mesh floor: {floor.triangles.shape[0]} triangles (V-trough, faces at {args.trough:g} degrees); "
          f"clump time step estimate {clumps.check_clump_time_step(state, contact, 2500.0, True):.3g} s, dt = {dt:g} s")
    for name, template in (("trimers", trimer), ("dimers", dimer)):
        props = clumps.clump_properties(template, r, 2500.0)
        summed = clumps.clump_properties(template, r, 2500.0, method="pebbles")
        print(f"{int(np.sum(kind == (name == 'dimers')))} {name} of {len(template)} overlapping pebbles; mass "
              f"{props['mass']:.4g} kg (voxel, union) vs {summed['mass']:.4g} kg (pebble sum counts overlaps twice); "
              f"principal moments {np.round(props['principal'], 8)}")
    n_steps = int(round(args.time / dt))
    save_every = max(n_steps // 40, 1)
    n_steps = save_every * (n_steps // save_every)
    t0 = time.perf_counter()
    path = os.path.join(args.out_dir, "clump_pour.h5")
    with H5MDWriter(path, dimension=3, box_edges=[side, side, height], attrs={"clumps": state.n_clumps}) as writer:
        result = run(clumps.clump_step, state, contact, n_steps, save_every=save_every, output=writer)
    final = result.state
    wall = time.perf_counter() - t0
    times = np.asarray(result.times)
    cv = np.asarray(result.frames["observables/clump_velocity"])
    mass = np.asarray(final.mass)
    kinetic = 0.5 * np.sum(mass[None, :] * np.sum(cv**2, axis=2), axis=1)
    z = np.asarray(final.position)[:, 2]
    in_reach = int(np.sum(np.asarray(mesh.active_contact_count(final.pebbles))))
    print(f"{n_steps} steps in {wall:.0f} s; {in_reach} pebble-mesh contacts at the end; final kinetic energy {kinetic[-1]:.3g} J (peak {kinetic.max():.3g} J); "
          f"clump centres settled between z = {z.min():.3f} and {z.max():.3f} m")
    pos = np.asarray(final.pebbles.position)
    body = np.asarray(final.body)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    colours = plt.get_cmap("tab10")
    for (x, _, zz), b in sorted(zip(pos, body), key=lambda t: t[0][1]):  # back to front (y)
        axes[0].add_patch(plt.Circle((x, zz), r, color=colours(b % 10), alpha=0.8, lw=0.3, ec="k"))
    xs = np.array([0.0, 0.5 * side, side])
    axes[0].plot(xs, np.abs(xs - 0.5 * side) * slope, "k-", lw=1.5, label="mesh floor")
    axes[0].set_aspect("equal")
    axes[0].set_xlim(0, side)
    axes[0].set_ylim(0, max(z.max() + 3 * r, rim + 0.05))
    axes[0].set_title("settled clumps, side view (colour = clump)")
    axes[0].set_xlabel("x [m]")
    axes[0].set_ylabel("z [m]")
    axes[1].semilogy(times, np.maximum(kinetic, 1e-12))
    axes[1].set_xlabel("time [s]")
    axes[1].set_ylabel("translational kinetic energy [J]")
    axes[1].set_title("pour and settling")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out_dir, "clump_pour.png"), dpi=110)
    print(f"H5MD {path}, figure {args.out_dir}/clump_pour.png")


if __name__ == "__main__":
    main()
