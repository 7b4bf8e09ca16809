"""3D dam break onto a mesh obstacle: a column of water collapses against a vertical cylinder loaded from a
triangle mesh (trimesh; an STL file works the same way), with the force the fluid exerts on it over time.

    python examples/dam_break_mesh.py [--dx 0.05] [--t-end 1.0] [--backend auto]

Tank 3 x 1 (x, y), column 1 x 1 x 1 at x = 0; cylinder of radius 0.15 and height 0.8 standing on the floor at
x = 2 (its mesh: trimesh.creation.cylinder).  ``Scene.add_obstacle_mesh`` fills its shell with wall particles
(Adami walls); ``sph.model.wall_force`` gives the fluid's force on them.  Writes dam_break_mesh.png (side
view at four times, and the force F(t)) and prints the peak force and the closest approach of any fluid particle
to a wall particle over the run (the runner's check stops the run below 0.25 dx).  The force has no closed
form here; tests/test_sph_mesh.py checks wall_force on a submerged mesh cube against the buoyancy ρ g V.
"""

import argparse
import math

import matplotlib

matplotlib.use("Agg")
import jax
import matplotlib.pyplot as plt
import numpy as np
import trimesh

from particlejax.core.runner import advance as advance_steps
from particlejax.sph import Scene, step
from particlejax.sph.model import wall_force

ap = argparse.ArgumentParser()
ap.add_argument("--dx", type=float, default=0.05)
ap.add_argument("--t-end", type=float, default=1.0)
ap.add_argument("--backend", default="auto", choices=["auto", "native", "xla"])
ap.add_argument("--out", default="dam_break_mesh.png")
args = ap.parse_args()

g, H, dx = 9.81, 1.0, args.dx
scene = Scene(dx, 3, h_factor=1.3, kernel="wendland")
scene.add_fluid_block([0.0, 0.0, 0.0], [1.0, 1.0, H])
scene.add_tank([0.0, 0.0, 0.0], [3.0, 1.0, 1.5 * H])
cylinder = trimesh.creation.cylinder(radius=0.15, height=0.8, sections=48)  # axis z, centred on the origin
scene.add_obstacle_mesh(cylinder, translate=[2.0, 0.5, 0.4])
n_obstacle = scene.last_obstacle_count
c0 = 10.0 * math.sqrt(2.0 * g * H)
h = 1.3 * dx
state, params = scene.build(sound_speed=c0, reference_density=1000.0, alpha=0.05, delta=0.1, gravity=[0.0, 0.0, -g],
                            dt=0.25 * h / c0, backend=args.backend)
cfg = state.config
nf = cfg.n_fluid
origin = np.asarray(cfg.origin)
xw = np.asarray(state.position) + origin
on_cylinder = (np.hypot(xw[:, 0] - 2.0, xw[:, 1] - 0.5) < 0.15 + 1e-6) & (xw[:, 2] > 0.0) & (xw[:, 2] < 0.8)
on_cylinder[:nf] = False
print(f"{nf} fluid, {cfg.n_total - nf} wall particles ({n_obstacle} in the cylinder's shell, {on_cylinder.sum()} selected), "
      f"backend {cfg.backend}")

chunk = max(1, int(round(0.01 / float(params.dt))))
advance = jax.jit(lambda s, p: advance_steps(step, s, p, chunk))
force = jax.jit(lambda s, p: wall_force(s, p, on_cylinder))
times, forces, snaps = [], [], []
s = state
snap_times = [0.0, 0.25 * args.t_end, 0.5 * args.t_end, args.t_end]
while float(s.time) < args.t_end:
    s = advance(s, params)
    if bool(s.overflowed()):
        s = s.reallocated()
    times.append(float(s.time))
    forces.append(np.asarray(force(s, params)))
    if len(snaps) < len(snap_times) and float(s.time) >= snap_times[len(snaps)]:
        snaps.append((float(s.time), np.asarray(s.position[:nf]) + origin))
if len(snaps) < len(snap_times):
    snaps.append((float(s.time), np.asarray(s.position[:nf]) + origin))
forces = np.array(forces)
closest = float(np.min(np.asarray(s.closest_wall)))

fig, axes = plt.subplots(1, len(snaps) + 1, figsize=(4 * (len(snaps) + 1), 3.2))
for ax, (t, x) in zip(axes, snaps):
    ax.scatter(x[:, 0], x[:, 2], s=0.5, c=x[:, 1], cmap="Blues")
    ax.add_patch(plt.Rectangle((1.85, 0.0), 0.3, 0.8, color="0.3"))
    ax.set_xlim(0, 3)
    ax.set_ylim(0, 1.5)
    ax.set_aspect("equal")
    ax.set_title(f"t = {t:.2f} s")
axes[-1].plot(times, forces[:, 0], label="F_x")
axes[-1].plot(times, forces[:, 2], label="F_z")
axes[-1].set_xlabel("t [s]")
axes[-1].set_ylabel("force on the cylinder [N]")
axes[-1].legend(fontsize=7)
fig.tight_layout()
fig.savefig(args.out, dpi=110)
i = int(np.argmax(forces[:, 0]))
# a coarse or short run may end before the front reaches the cylinder: no push, rather than "peak -0 N"
peak = (f"peak F_x = {forces[i, 0]:.4g} N at t = {times[i]:.3f} s" if forces[i, 0] > 0.0
        else f"F_x never positive up to t = {times[-1]:.3f} s (no downstream push on the cylinder)")
print(f"wrote {args.out}; {peak}; "
      f"closest approach of fluid to any wall particle: {closest / dx:.2f} dx (entering a wall trips below 0.25 dx)")
