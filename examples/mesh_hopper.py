"""Spheres poured through a conical hopper (an STL triangle mesh) onto a tessellated floor: H5MD and pictures.

The hopper is built with trimesh, written as STL and read back with
``particlejax.dem.mesh.load_mesh`` (the path a CAD file takes); the floor is a
``grid_mesh``.  Prints how many spheres passed the outlet.

    python examples/mesh_hopper.py [--out examples_output] [--steps 20000]
"""

import argparse
from pathlib import Path

import numpy as np
import trimesh

from particlejax import dem
from particlejax.core.io import H5MDWriter
from particlejax.core.plotting import particles_png
from particlejax.core.runner import run
from particlejax.dem import generate, mesh


def hopper_stl(path: Path, top_radius=0.06, top=0.12, outlet_radius=0.016, outlet=0.05, segments=24) -> Path:
    """An open conical frustum (no lid, no bottom) as an STL file."""
    angle = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = lambda r, z: np.stack([r * np.cos(angle), r * np.sin(angle), np.full(segments, z)], axis=1)  # noqa: E731
    vertices = np.concatenate([ring(outlet_radius, outlet), ring(top_radius, top)])
    faces = []
    for k in range(segments):
        a, b = k, (k + 1) % segments
        faces += [[a, b, segments + b], [a, segments + b, segments + a]]
    trimesh.Trimesh(vertices, np.array(faces), process=False).export(path)
    return path


def main(out: str, steps: int) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    hopper = mesh.load_mesh(hopper_stl(out / "hopper.stl"))
    floor = mesh.grid_mesh([-0.25, -0.25, 0.0], [0.25, 0.25, 0.0], (10, 10))  # spheres roll far: a wide floor
    radii = generate.radii_lognormal(300, median=0.004, sigma=0.1, r_min=0.0033, r_max=0.005, seed=1)
    lower, upper = np.array([-0.035, -0.035, 0.13]), np.array([0.035, 0.035, 0.3])
    position = generate.random_packing(radii, lower, upper, seed=2)
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, normal_damping=0.3,
                                      shear_damping=0.1, friction=0.4, gravity=(0, 0, -9.81))
    box, origin = [0.52, 0.52, 0.32], [-0.26, -0.26, -0.01]
    domain = dict(box=box, origin=origin, density=2500.0, meshes=[hopper, floor])
    probe = dem.init(position, radii, params, dt=1e-6, **domain)
    dt = 0.1 * float(dem.critical_time_step(probe, params))
    state = dem.init(position, radii, params, dt=dt, **domain)
    particles_png(out / "hopper_start.png", state.position, state.radius, state.velocity, title="t = 0")
    with H5MDWriter(out / "hopper.h5", dimension=3, box_edges=box,
                    attrs={"dt": dt, "example": "mesh_hopper"}) as writer:
        result = run(dem.step, state, params, steps, save_every=steps // 20, output=writer)
    final = result.state
    particles_png(out / "hopper_end.png", final.position, final.radius, final.velocity,
                  title=f"t = {float(final.time):.3f} s")
    z = np.asarray(final.position)[:, 2]
    print(f"{final.n_particles} spheres, {hopper.triangles.shape[0]} + {floor.triangles.shape[0]} triangles, "
          f"dt = {dt:.2e} s, {steps} steps in {result.wall_time:.1f} s ({result.reallocations} reallocations, "
          f"{final.meshes.capacity} mesh candidates per sphere)")
    print(f"{int(np.sum(z < 0.05))} spheres passed the outlet, {int(np.sum(z < 0.0))} below the floor (rolled off its edge)")
    print(f"wrote {out / 'hopper.h5'}, {out / 'hopper.stl'} and PNG pictures")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="examples_output")
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    main(args.out, args.steps)
