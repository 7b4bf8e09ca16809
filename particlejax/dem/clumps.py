"""Clumps: rigid bodies made of overlapping spheres (discs in 2D), PFC's ``clump``.

A clump is a set of *pebbles* (member spheres) fixed in a body frame.  The
pebbles are ordinary DEM particles of a :class:`~particlejax.dem.state.DEMState`
(``ClumpState.pebbles``): contacts with other pebbles and walls are computed by
:func:`particlejax.dem.step.compute_forces` (read-only use), pairs of pebbles of
the *same* clump are removed from the neighbour table (they would only exchange
a large internal force that cancels), and the pebble forces are summed onto the
body:

    F = sum_p f_p + M g,      T = sum_p (r_p x f_p + tau_p),     r_p = R(q) b_p

with ``b_p`` the pebble's offset in the body (principal-axis) frame.

Mass properties (:func:`clump_properties`): the member spheres overlap, so the
body's mass, centre and inertia tensor are integrated over the *union* of the
pebbles on a regular voxel grid (midpoint rule, ``resolution`` cells along the
longest side; error ~ 1/resolution^2 for the smooth parts, ~1/resolution at the
surface).  ``method="pebbles"`` sums the pebbles' own properties instead (exact
only for non-overlapping pebbles; it counts overlaps twice, PFC's default).

Integration (leapfrog, second order, time-reversible):

* translation: ``V(n+1/2) = V(n-1/2) + F/M dt``, ``X(n+1) = X(n) + V dt``;
* rotation 3D: the world angular momentum ``L`` is kicked by the torque
  (``L(n+1/2) = L(n-1/2) + T dt``), then the orientation quaternion ``q`` is
  advanced by the free-rotor splitting of Dullweber, Leimkuhler & McLachlan
  (1997, "Symplectic splitting methods for rigid body molecular dynamics",
  J. Chem. Phys. 107, 5840): exact rotations about the principal axes
  1(dt/2) 2(dt/2) 3(dt) 2(dt/2) 1(dt/2).  It conserves |L| exactly and the
  energy without drift (symplectic), and keeps ``q`` a unit quaternion;
* rotation 2D: ``omega = L / I``, ``theta(n+1) = theta(n) + omega dt``.

Contact dashpots use the half-step velocities (``V(n-1/2) + omega x r``), an
O(dt) offset like the plain step without ``predict_velocity``.  PFC local
damping (``init(..., local_damping=True)``) acts on the body force and torque.

What else ``clump_step`` carries over from ``dem.step``: plane walls moving with
their velocity, servo-controlled box walls (:func:`add_servo`; wall stresses from
the pebbles' wall contacts), triangle meshes, rolling resistance and parallel
bonds between pebbles of different clumps (with the step of breakage stamped).
Several templates share one state (:func:`init_clumps`).  Fixed (kinematic)
pebbles are refused.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_integer, check_positive, pytree_dataclass, static_field
from particlejax.core import clock
from particlejax.core.pytree import fit_buffer_widths
from particlejax.dem.init import init
from particlejax.dem.params import split
from particlejax.dem.state import DEMState, check_static_params, remap_history
from particlejax.dem.step import compute_forces


# -- mass properties ---------------------------------------------------------


def clump_properties(offsets, radii, density: float = 1.0, *, method: str = "voxel", resolution: int = 64) -> dict:
    """Mass, centre of mass and inertia of the union of pebbles (module doc).

    Args:
      offsets: (P, dim) pebble centres in any frame; radii: (P,) radii (> 0).
      density: material density (> 0); 2D masses are per unit thickness.
      method: "voxel" (union of the pebbles, voxel integration) or "pebbles" (sum over pebbles).
      resolution: voxel cells along the longest side of the bounding box (>= 8).

    Returns a dict with ``mass``, ``volume``, ``centre`` (dim,), ``inertia`` about the centre
    ((3, 3) tensor in 3D, scalar in 2D), and in 3D ``principal`` (3,) moments and ``axes`` (3, 3)
    whose columns are the principal axes (a right-handed frame).
    """
    offsets = np.atleast_2d(np.asarray(offsets, float))
    if offsets.ndim != 2 or offsets.shape[1] not in (2, 3) or len(offsets) == 0:
        raise ParameterError(f"offsets must have shape (P, 2) or (P, 3) with P >= 1; got {offsets.shape}")
    _check_finite("offsets", offsets)
    radii = _shaped("radii", radii, (len(offsets),), "one radius or one per pebble", broadcast=True)
    check_positive("radii", radii)
    check_positive("density", density)
    if method not in ("voxel", "pebbles"):
        raise ParameterError(f"method must be 'voxel' or 'pebbles'; got {method!r}")
    dim = offsets.shape[1]
    if method == "pebbles":
        vol = 4.0 / 3.0 * np.pi * radii**3 if dim == 3 else np.pi * radii**2
        m = density * vol
        mass = m.sum()
        centre = (m[:, None] * offsets).sum(0) / mass
        d = offsets - centre
        if dim == 2:
            inertia = float(np.sum(0.5 * m * radii**2 + m * np.sum(d * d, axis=1)))
        else:
            own = 0.4 * m * radii**2
            inertia = np.sum(own[:, None, None] * np.eye(3) + m[:, None, None] * (np.sum(d * d, 1)[:, None, None] * np.eye(3)
                                                                                      - d[:, :, None] * d[:, None, :]), axis=0)
        volume = float(vol.sum())
    else:
        check_integer("resolution", resolution, 8)  # 8.7 was truncated to 8
        lo = (offsets - radii[:, None]).min(0)
        hi = (offsets + radii[:, None]).max(0)
        h = float((hi - lo).max()) / int(resolution)
        # cells centred on the bounding box (anchored at `lo`, the overhang fell on the upper side only and moved the
        # centre of a symmetric dimer by ~h/2 off its axis, with unequal moments that should be equal)
        counts = [int(np.ceil((hi[a] - lo[a]) / h - 1e-9)) for a in range(dim)]
        axes = [0.5 * (lo[a] + hi[a]) + h * (np.arange(counts[a]) - 0.5 * (counts[a] - 1)) for a in range(dim)]
        grids = np.meshgrid(*axes, indexing="ij")
        pts = np.stack([g.ravel() for g in grids], axis=1)
        inside = np.zeros(len(pts), bool)
        for p_index, (c, r) in enumerate(zip(offsets, radii)):
            held = np.sum((pts - c) ** 2, axis=1) <= r * r
            if not held.any():  # else zero mass and a NaN centre, reported later as a non-finite position
                raise ParameterError(f"resolution must be larger: pebble {p_index} (radius {r:g}) holds no voxel of the "
                                     f"{int(resolution)}-cell grid across the clump (cell {h:g}); use resolution >= "
                                     f"{int(np.ceil(2 * float((hi - lo).max()) / r))} or method='pebbles'")
            inside |= held
        pts = pts[inside]
        cell = h**dim
        volume = float(len(pts) * cell)
        mass = density * volume
        centre = pts.mean(0)
        d = pts - centre
        if dim == 2:
            inertia = float(density * cell * np.sum(d * d))
        else:
            inertia = density * cell * (np.sum(d * d) * np.eye(3) - d.T @ d)
    out = {"mass": float(mass), "volume": volume, "centre": centre, "inertia": inertia}
    if dim == 3:
        principal, axes_ = np.linalg.eigh(inertia)
        if np.linalg.det(axes_) < 0:
            axes_[:, 2] *= -1.0
        out["principal"], out["axes"] = principal, axes_
    return out


# -- quaternions (w, x, y, z), body -> world ---------------------------------


def quat_multiply(a: jax.Array, b: jax.Array) -> jax.Array:
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack([aw * bw - ax * bx - ay * by - az * bz,
                      aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx,
                      aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_to_matrix(q: jax.Array) -> jax.Array:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion of a rotation matrix (host side; Shepperd's method)."""
    m = np.asarray(m, float)
    t = np.trace(m)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        k = int(np.argmax(np.diag(m)))
        i, j = (k + 1) % 3, (k + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[k, k] - m[i, i] - m[j, j])
        q = np.zeros(4)
        q[0] = (m[j, i] - m[i, j]) / s
        q[1 + k] = 0.25 * s
        q[1 + i] = (m[i, k] + m[k, i]) / s
        q[1 + j] = (m[j, k] + m[k, j]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def _axis_rotation(q, pi, inertia, axis: int, h):
    """Exact flow of H_k = pi_k^2 / (2 I_k) for time h: rotate the body about its axis k by phi = h pi_k / I_k."""
    phi = h * pi[:, axis] / inertia[:, axis]
    c, s = jnp.cos(0.5 * phi), jnp.sin(0.5 * phi)
    r = jnp.zeros(q.shape, q.dtype).at[:, 0].set(c).at[:, 1 + axis].set(s)
    q = quat_multiply(q, r)
    # body angular momentum seen from the rotated frame: pi <- R_k(phi)^T pi
    i, j = (axis + 1) % 3, (axis + 2) % 3
    cp, sp = jnp.cos(phi), jnp.sin(phi)
    pi_i = cp * pi[:, i] + sp * pi[:, j]
    pi_j = -sp * pi[:, i] + cp * pi[:, j]
    pi = pi.at[:, i].set(pi_i).at[:, j].set(pi_j)
    return q, pi


def free_rotor(q: jax.Array, angular_momentum: jax.Array, inertia: jax.Array, dt) -> jax.Array:
    """Advance orientations ``q`` (C, 4) of free rigid bodies with world angular momentum ``L`` (C, 3) and
    principal moments ``inertia`` (C, 3) by ``dt`` (DLM splitting, module doc); returns the new unit quaternions."""
    pi = jnp.einsum("cji,cj->ci", quat_to_matrix(q), angular_momentum)  # body frame: R^T L
    for axis, h in ((0, 0.5), (1, 0.5), (2, 1.0), (1, 0.5), (0, 0.5)):
        q, pi = _axis_rotation(q, pi, inertia, axis, h * dt)
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def _rotation(orientation: jax.Array, dim: int) -> jax.Array:
    if dim == 3:
        return quat_to_matrix(orientation)
    c, s = jnp.cos(orientation), jnp.sin(orientation)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def _cross(a, b, dim):
    if dim == 3:
        return jnp.cross(a, b)
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _spin_cross(w, r, dim):
    """omega x r (2D: omega scalar)."""
    if dim == 3:
        return jnp.cross(w, r)
    return w[..., None] * jnp.stack([-r[..., 1], r[..., 0]], -1)


# -- state -------------------------------------------------------------------


@pytree_dataclass
class ClumpState:
    """Rigid clumps and their pebbles (implements the core runner protocol through ``pebbles``).

    Attributes:
      pebbles: the member spheres as a DEM state (positions follow the bodies; contact histories live here).
      body: (N,) clump index of every pebble.
      offset: (N, dim) pebble centre in its body's principal frame, relative to the centre of mass.
      position: (C, dim) centres of mass; velocity: (C, dim) half-step velocities.
      orientation: (C, 4) unit quaternions body -> world in 3D, (C,) angles in 2D.
      angular_momentum: (C, 3) world-frame (3D), (C,) (2D), half-step values.
      mass: (C,); inertia: (C, 3) principal moments (3D), (C,) (2D).
      volume: (C,) solid volume (area in 2D) of each clump: the union of its pebbles (``method="voxel"``) or
        their sum (``"pebbles"``, overlaps counted twice); what :func:`particlejax.dem.analysis.porosity` uses.
    """

    pebbles: DEMState
    body: jax.Array
    offset: jax.Array
    position: jax.Array
    velocity: jax.Array
    orientation: jax.Array
    angular_momentum: jax.Array
    mass: jax.Array
    inertia: jax.Array
    volume: jax.Array
    # init_clumps(allow_unstable_dt=True): the clump time step was not checked, so check_params does not check it
    allow_unstable_dt: bool = static_field(False)

    @property
    def n_clumps(self) -> int:
        return self.position.shape[0]

    @property
    def step_count(self):
        return self.pebbles.step_count

    @property
    def time(self):
        return self.pebbles.time

    @property
    def dt(self):
        return self.pebbles.dt

    def frame(self) -> dict[str, jax.Array]:
        # per-clump arrays are (C, ...), not per-particle (N, ...): H5MD observables
        return {"position": self.pebbles.position, "velocity": self.pebbles.velocity, "radius": self.pebbles.radius,
                "observables/clump_position": self.position, "observables/clump_velocity": self.velocity,
                "observables/clump_orientation": self.orientation}

    def overflowed(self) -> jax.Array:
        return self.pebbles.overflowed()

    fit_checkpoint = fit_buffer_widths  # resume: its neighbour buffers at a checkpoint's widths

    def check_params(self, params: Any) -> None:
        """The runner's hook (``run`` calls it on concrete params): the pebbles' checks (the law and damping mode
        built in, the ranges, a friction, local damping, rolling resistance or bond the state was built without
        and would ignore), and the clumps' time step (:func:`check_clump_time_step`) in place of the spheres'.
        Without it ``run(clump_step, ...)`` checked nothing: a friction of 0.8 on a state built without friction
        ran frictionless, and a stiffness the time step could not carry ran until it blew up."""
        from particlejax.dem.params import DEMParams, HertzMindlin, LinearContact

        self.pebbles.check_params(params)  # built with allow_unstable_dt: no sphere time-step check there
        if self.allow_unstable_dt or not isinstance(params, (LinearContact, HertzMindlin, DEMParams)):
            return
        density = float(np.median(np.asarray(self.mass) / np.asarray(self.volume)))  # for the Hertz estimate
        try:
            check_clump_time_step(self, params, density)
        except ParameterError as err:
            raise ParameterError(f"with the parameters of this run: {err}") from None

    def reallocated(self, overflowed: "ClumpState | None" = None) -> "ClumpState":
        grown = self.pebbles.reallocated(None if overflowed is None else overflowed.pebbles)
        return dataclasses.replace(self, pebbles=dataclasses.replace(grown, neighbors=_mask_neighbors(grown.neighbors, self.body)))

    def health(self) -> dict[str, jax.Array]:
        out = dict(self.pebbles.health())
        out.update({"clump position": self.position, "clump velocity": self.velocity,
                    "clump orientation": self.orientation, "clump angular momentum": self.angular_momentum})
        return out

    def instability_hint(self, params: Any) -> str:
        return self.pebbles.instability_hint(params)


def _mask_neighbors(neighbors, body):
    """Drop neighbour slots that pair two pebbles of the same clump."""
    idx = neighbors.idx
    n = idx.shape[0]
    same = (idx < n) & (body[jnp.minimum(idx, n - 1)] == body[:, None])
    return dataclasses.replace(neighbors, idx=jnp.where(same, n, idx))


def angular_velocity(state: ClumpState) -> jax.Array:
    """World angular velocity of every clump: R I^-1 R^T L (3D), L / I (2D)."""
    dim = state.position.shape[1]
    if dim == 2:
        return state.angular_momentum / state.inertia
    rot = quat_to_matrix(state.orientation)
    pi = jnp.einsum("cji,cj->ci", rot, state.angular_momentum)
    return jnp.einsum("cij,cj->ci", rot, pi / state.inertia)


def _arms(state: ClumpState) -> jax.Array:
    dim = state.position.shape[1]
    rot = _rotation(state.orientation, dim)
    return jnp.einsum("nij,nj->ni", rot[state.body], state.offset)


def init_clumps(position, template_offsets, template_radii, params, *, dt: float, density: float = 1.0,
                orientation=None, velocity=None, angular_velocity=None, walls=None, method: str = "voxel",
                resolution: int = 64, template=None, **init_kwargs) -> ClumpState:
    """Clumps of one or several templates placed with their centres of mass at ``position`` (C, dim).

    Args:
      template_offsets, template_radii: (P, dim), (P,) pebbles of the template in any frame; the body frame
        is moved to the template's centre of mass and principal axes (:func:`clump_properties`).  Several
        templates (PFC's clump templates in one sample): a list of (P_k, dim) arrays and one radii entry per
        template, a list or an array ((P_k,) radii or one radius each), or one radius for all, with ``template`` choosing each clump's.  A one-pebble template is a
        sphere (with ``method="pebbles"`` its inertia is exactly 2/5 m r^2), so spheres and clumps mix.
      template: (C,) index of each clump's template, 0 <= template < number of templates; default 0 for all.
      params: contact parameters (or DEMParams), as for :func:`particlejax.dem.init`.
      orientation: (C, 4) unit quaternions (3D) or (C,) angles (2D) of the principal frame; default identity.
      velocity, angular_velocity: initial (half-step) centre velocities (C, dim) and world angular
        velocities (C, 3) / (C,); default 0.
      method, resolution: mass properties (:func:`clump_properties`).
      init_kwargs: passed on to :func:`particlejax.dem.init` for the pebbles (walls, local_damping, ...).
    """
    position = np.atleast_2d(np.asarray(position, float))
    if position.ndim != 2 or position.shape[1] not in (2, 3) or len(position) == 0:
        raise ParameterError(f"position must have shape (C, 2) or (C, 3) with C >= 1 clumps; got {position.shape}")
    _check_finite("position", position)
    c, dim = position.shape
    templates = _templates(template_offsets, template_radii, dim)
    template = _template_index(template, c, len(templates))
    body_offsets, props = [], []
    for offsets, radii in templates:
        props.append(clump_properties(offsets, radii, density, method=method, resolution=resolution))
        moved = offsets - props[-1]["centre"]
        body_offsets.append(moved @ props[-1]["axes"] if dim == 3 else moved)  # along the principal axes (3D)
    if dim == 3:
        inertia = np.stack([props[t]["principal"] for t in template]).reshape(c, 3)
        if orientation is None:
            orientation = np.tile([1.0, 0.0, 0.0, 0.0], (c, 1))
        orientation = _shaped("orientation", orientation, (c, 4), "one unit quaternion (w, x, y, z) per clump")
        norms = np.linalg.norm(orientation, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            raise ParameterError("orientation must hold unit quaternions (w, x, y, z), |q| = 1")
        rot = np.asarray(quat_to_matrix(jnp.asarray(orientation)))
    else:
        inertia = np.array([props[t]["inertia"] for t in template], float).reshape(c)
        orientation = np.zeros(c) if orientation is None else _shaped("orientation", orientation, (c,), "one angle or one per clump",
                                                                     broadcast=True)
        cs, sn = np.cos(orientation), np.sin(orientation)
        rot = np.stack([np.stack([cs, -sn], -1), np.stack([sn, cs], -1)], -2)
    # pebbles clump by clump: body (N,) is sorted, each clump's pebbles in its template's order
    body = np.repeat(np.arange(c), [len(templates[t][1]) for t in template])
    offset = np.concatenate([body_offsets[t] for t in template]).reshape(len(body), dim)
    radius = np.concatenate([templates[t][1] for t in template]).reshape(len(body))
    arms = np.einsum("nij,nj->ni", rot[body], offset)
    peb_pos = position[body] + arms
    mass = np.array([props[t]["mass"] for t in template], float).reshape(c)
    solid = np.array([props[t]["volume"] for t in template], float).reshape(c)
    velocity = np.zeros((c, dim)) if velocity is None else _shaped("velocity", velocity, (c, dim), "one velocity per clump")
    spin_shape = (c, 3) if dim == 3 else (c,)
    omega = (np.zeros(spin_shape) if angular_velocity is None else
             _shaped("angular_velocity", angular_velocity, spin_shape, "one angular velocity per clump"))
    if dim == 3:
        # L = R I R^T omega
        ang_mom = np.einsum("cij,cj->ci", rot, inertia * np.einsum("cji,cj->ci", rot, omega))
    else:
        ang_mom = inertia * omega
    peb_vel = velocity[body] + (np.cross(omega[body], arms) if dim == 3 else
                                omega[body][:, None] * np.stack([-arms[:, 1], arms[:, 0]], -1))
    if "fixed" in init_kwargs:
        raise ParameterError("init_clumps does not take 'fixed': clump_step moves every body (kinematic clumps are not "
                             "implemented); prescribe wall or mesh motion instead")
    if init_kwargs.get("backend", "xla") == "native":  # clump_step is XLA only: the request was dropped silently
        from particlejax.dem.native import refuse_unsupported

        refuse_unsupported(["clumps"])
    init_kwargs.setdefault("rotation", True)
    overlap_limit = init_kwargs.pop("max_initial_overlap", 0.1)
    allow_unstable_dt = bool(init_kwargs.pop("allow_unstable_dt", False))
    # dem.init's time-step check sees single pebbles; the clump estimate below replaces it.
    pebbles = init(peb_pos, radius, params, dt=dt, density=density, walls=walls, velocity=peb_vel,
                   max_initial_overlap=10.0, allow_unstable_dt=True, **init_kwargs)
    # Each pebble's dashpot sees the clump's mass (PFC: contact effective mass from the bodies); the overlap check
    # above is relaxed because pebbles of one clump overlap by design, so check the inter-clump overlaps here,
    # and the pebbles against plane and mesh walls.
    _check_clump_overlaps(peb_pos, radius, body, overlap_limit)
    if walls is not None:
        from particlejax.dem.init import _check_walls

        _check_walls(walls, peb_pos, radius, overlap_limit)
    if pebbles.meshes is not None:
        from particlejax.dem.mesh import check_initial_overlap

        check_initial_overlap(pebbles.meshes, pebbles.position, pebbles.radius, overlap_limit)
    pebbles = dataclasses.replace(pebbles, mass=jnp.asarray(mass[body], pebbles.mass.dtype),
                                  neighbors=_mask_neighbors(pebbles.neighbors, jnp.asarray(body)))
    f = pebbles.position.dtype
    state = ClumpState(pebbles=pebbles, body=jnp.asarray(body, jnp.int32), offset=jnp.asarray(offset, f),
                       position=jnp.asarray(position, f), velocity=jnp.asarray(velocity, f),
                       orientation=jnp.asarray(orientation, f), angular_momentum=jnp.asarray(ang_mom, f),
                       mass=jnp.asarray(mass, f), inertia=jnp.asarray(inertia, f), volume=jnp.asarray(solid, f),
                       allow_unstable_dt=allow_unstable_dt)
    check_clump_time_step(state, params, density, allow_unstable_dt)
    return state


def _templates(template_offsets, template_radii, dim: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """One template ((P, dim) offsets, (P,) radii) or several (lists of them) as a list of (offsets, radii)."""
    # several templates: a sequence whose items are (P_k, dim) arrays (a list, or a (K, P, dim) array)
    if isinstance(template_offsets, (list, tuple)):
        several = len(template_offsets) > 0 and np.ndim(template_offsets[0]) == 2
    else:
        several = np.ndim(template_offsets) == 3
    offset_list = list(template_offsets) if several else [template_offsets]
    # several templates: any non-scalar template_radii gives one entry per template, a numpy array as a list (an
    # array [0.05, 0.03] was broadcast to each template's pebbles while the list [0.05, 0.03] gave each template one)
    if several and not isinstance(template_radii, (list, tuple)) and np.ndim(template_radii) >= 1:
        template_radii = list(np.asarray(template_radii, float))
    if several and isinstance(template_radii, (list, tuple)):
        if len(template_radii) != len(offset_list):
            raise ParameterError(f"template_radii must give one entry per template ({len(offset_list)}); "
                                 f"got {len(template_radii)}")
        radius_list = list(template_radii)
    else:
        radius_list = [template_radii] * len(offset_list)
    out = []
    for k, (offsets, radii) in enumerate(zip(offset_list, radius_list)):
        offsets = np.atleast_2d(np.asarray(offsets, float))
        name = f"template_offsets[{k}]" if several else "template_offsets"
        if offsets.ndim != 2 or offsets.shape[1] != dim or len(offsets) == 0:
            raise ParameterError(f"{name} must be (P, {dim}) with P >= 1 pebbles, {dim}D like position; "
                                 f"got shape {offsets.shape}")
        _check_finite(name, offsets)
        try:
            radii = np.broadcast_to(np.asarray(radii, float), (len(offsets),)).copy()
        except ValueError:
            raise ParameterError(f"template_radii{f'[{k}]' if several else ''} must be one radius or {len(offsets)} "
                                 f"(one per pebble); got shape {np.shape(radii)}") from None
        if not np.all(radii > 0):
            raise ParameterError(f"template_radii{f'[{k}]' if several else ''} must be > 0; got {radii}")
        out.append((offsets, radii))
    return out


def _check_finite(name: str, arr: np.ndarray) -> None:
    """NaN or inf offsets raised a raw numpy error in the voxel integration (``int(nan)``), or went on as NaN."""
    bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(-1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ParameterError(f"{name} must be finite; row {i} is {arr[i].tolist()}")


def _shaped(name: str, value, shape: tuple, what: str, broadcast: bool = False) -> np.ndarray:
    """``value`` as a finite float array of ``shape`` (reshaped, or broadcast when ``broadcast``), or a
    ParameterError naming it (numpy's reshape and broadcast errors did not)."""
    arr = np.asarray(value, float)
    try:
        arr = np.broadcast_to(arr, shape).copy() if broadcast else arr.reshape(shape)
    except ValueError:
        raise ParameterError(f"{name} must have shape {shape} ({what}); got shape {arr.shape}") from None
    _check_finite(name, np.atleast_1d(arr))
    return arr


def _template_index(template, c: int, n_templates: int) -> np.ndarray:
    """Each clump's template index, checked: (C,) integers in [0, n_templates)."""
    if template is None:
        return np.zeros(c, int)
    index = np.asarray(template)
    if index.ndim == 0:
        index = np.full(c, index)
    if index.shape != (c,) or not np.issubdtype(index.dtype, np.integer):
        raise ParameterError(f"template must be ({c},) integers, one template index per clump; "
                             f"got shape {index.shape}, dtype {index.dtype}")
    if index.size and (index.min() < 0 or index.max() >= n_templates):
        raise ParameterError(f"template indices must lie in 0 <= template < {n_templates} (the number of templates); "
                             f"got {index.min()} .. {index.max()}")
    return index.astype(int)


def check_clump_time_step(state: ClumpState, params, density=None, allow_unstable_dt: bool = False) -> float:
    """Refuse ``dt`` at or above the clumps' critical time step (:func:`particlejax.dem.timestep.clump_critical_time_step`;
    with the linear law also above ``LINEAR_DT_FRACTION`` of it and with Hertz above ``HERTZ_DT_FRACTION``, as
    :func:`particlejax.dem.init.check_time_step`).
    Returns the estimate."""
    from particlejax.dem.init import check_dt_fraction
    from particlejax.dem.timestep import clump_critical_time_step

    crit = clump_critical_time_step(state, params, density)
    dt = float(state.dt)
    if allow_unstable_dt:
        return crit
    if dt >= crit:
        raise ParameterError(
            f"dt = {dt:.4g} is at or above the clumps' critical time step {crit:.4g} (body mass and principal inertia "
            f"against the pebble contact stiffness; allowed: 0 < dt < {crit:.4g}; reduce dt, or pass "
            "allow_unstable_dt=True to override)")
    check_dt_fraction(dt, crit, split(params)[0], "the clumps' critical time step")
    return crit


def _check_clump_overlaps(pos, radius, body, limit: float = 0.1):
    from scipy.spatial import cKDTree

    pairs = cKDTree(pos).query_pairs(2.0 * radius.max(), output_type="ndarray")
    if len(pairs) == 0:
        return
    i, j = pairs[:, 0], pairs[:, 1]
    other = body[i] != body[j]
    i, j = i[other], j[other]
    overlap = radius[i] + radius[j] - np.linalg.norm(pos[i] - pos[j], axis=1)
    ratio = overlap / np.minimum(radius[i], radius[j])
    if ratio.size and ratio.max() > limit:
        a = int(np.argmax(ratio))
        raise ParameterError(f"pebbles {i[a]} and {j[a]} of clumps {body[i[a]]} and {body[j[a]]} overlap by "
                             f"{ratio[a]:.1%} of the smaller radius (allowed up to {limit:.0%}); place the clumps apart")


def add_servo(state: ClumpState, params, target_stress, **kwargs) -> ClumpState:
    """Put the box walls of a clump sample under stress control (:func:`particlejax.dem.servo.add_servo`, same
    arguments); :func:`clump_step` then moves them as ``dem.step`` does, from the pebbles' wall contacts."""
    from particlejax.dem.servo import add_servo as add_pebble_servo

    return dataclasses.replace(state, pebbles=add_pebble_servo(state.pebbles, params, target_stress, **kwargs))


# -- step --------------------------------------------------------------------


def clump_step(state: ClumpState, params) -> ClumpState:
    """One leapfrog step of rigid clumps (module doc)."""
    peb = state.pebbles
    config = peb.config
    check_static_params(config, params)  # the other law's parameters would run the other physics
    if config.backend == "native":  # a state switched by hand (static: refused at trace time)
        from particlejax.dem.native import refuse_unsupported

        refuse_unsupported(["clumps"])
    dim = config.dim
    dt = peb.dt
    c = state.n_clumps
    full_params = params
    contact = split(params)[0]
    arms = _arms(state)
    omega = angular_velocity(state)
    # neighbour table at the current pebble positions, same-clump pairs removed, histories carried over
    neighbors, rebuilt = peb.neighbors.update_fn.with_flag(peb.position, peb.neighbors)
    neighbors = _mask_neighbors(neighbors, state.body)
    keep = lambda h, o, n: h  # noqa: E731
    shear = peb.shear
    if shear is not None:
        shear = jax.lax.cond(rebuilt, remap_history, keep, shear, peb.neighbors.idx, neighbors.idx)
    rolling = peb.rolling
    if rolling is not None:
        rolling = jax.lax.cond(rebuilt, remap_history, keep, rolling, peb.neighbors.idx, neighbors.idx)
    meshes = peb.meshes
    if meshes is not None:
        from particlejax.dem.mesh import update_candidates

        # mesh candidates at the current pebble positions (skin criterion), histories remapped by element id
        meshes = update_candidates(meshes, peb.position, peb.radius)
    pebble_velocity = state.velocity[state.body] + _spin_cross(omega[state.body], arms, dim)
    peb = dataclasses.replace(
        peb, neighbors=neighbors, shear=shear, rolling=rolling, velocity=pebble_velocity, meshes=meshes,
        angular_velocity=omega[state.body] if peb.angular_velocity is not None else None,
        acceleration=None if peb.acceleration is None else jnp.zeros_like(peb.acceleration),
        angular_acceleration=None if peb.angular_acceleration is None else jnp.zeros_like(peb.angular_acceleration))
    result = compute_forces(peb, params)
    bonds = result.bonds
    if bonds is not None:
        from particlejax.dem.bonds import record_breakage

        bonds = record_breakage(bonds, peb.step_count)  # as dem.step: the step each bond broke in
    force = jax.ops.segment_sum(result.force, state.body, num_segments=c) + state.mass[:, None] * contact.gravity
    moment = _cross(arms, result.force, dim)
    if result.torque is not None:
        moment = moment + result.torque
    torque = jax.ops.segment_sum(moment, state.body, num_segments=c)
    if config.local_damping:
        force = force - contact.local_damping * jnp.abs(force) * jnp.sign(state.velocity)
        torque = torque - contact.local_damping * jnp.abs(torque) * jnp.sign(omega)
    velocity = state.velocity + force / state.mass[:, None] * dt
    position = state.position + velocity * dt
    angular_momentum = state.angular_momentum + torque * dt
    if dim == 3:
        orientation = free_rotor(state.orientation, angular_momentum, state.inertia, dt)
    else:
        orientation = state.orientation + angular_momentum / state.inertia * dt
    new = dataclasses.replace(state, position=position, velocity=velocity, orientation=orientation,
                              angular_momentum=angular_momentum)
    new_arms = _arms(new)
    new_omega = angular_velocity(new)
    walls = peb.walls
    servo = peb.servo
    if servo is not None:
        from particlejax.dem.servo import servo_update

        # wall stresses from this step's pebble contacts, as dem.step; the quasi-static gain cap's bulk density
        # from the bodies' masses (each pebble carries its whole clump's mass for the dashpots)
        walls, servo = servo_update(peb, full_params, total_mass=jnp.sum(state.mass))
    if walls is not None:
        walls = dataclasses.replace(walls, point=walls.point + walls.velocity * dt)
    if meshes is not None:
        from particlejax.dem.mesh import advance

        meshes = advance(dataclasses.replace(meshes, history=result.mesh_history), dt)
    time, time_error = clock.advance(peb.time, peb.time_error, dt)
    pebbles = dataclasses.replace(
        peb,
        position=position[state.body] + new_arms,
        velocity=velocity[state.body] + _spin_cross(new_omega[state.body], new_arms, dim),
        angular_velocity=new_omega[state.body] if peb.angular_velocity is not None else None,
        shear=result.shear, wall_shear=result.wall_shear, rolling=result.rolling, wall_rolling=result.wall_rolling,
        bonds=bonds, walls=walls, servo=servo, meshes=meshes, time=time, time_error=time_error,
        step_count=peb.step_count + 1,
        overflow=peb.overflow | (neighbors.did_buffer_overflow != 0))
    return dataclasses.replace(new, pebbles=pebbles)


def kinetic_energy(state: ClumpState) -> dict[str, jax.Array]:
    """Translational and rotational kinetic energy of the clumps (half-step velocities)."""
    translational = 0.5 * jnp.sum(state.mass * jnp.sum(state.velocity**2, axis=1))
    omega = angular_velocity(state)
    rotational = 0.5 * jnp.sum(state.angular_momentum * omega)
    return {"translational": translational, "rotational": rotational, "total": translational + rotational}


def total_angular_momentum(state: ClumpState) -> jax.Array:
    """sum_c (L_c + M_c X_c x V_c) about the origin ((3,) in 3D, scalar in 2D)."""
    dim = state.position.shape[1]
    orbital = _cross(state.position, state.mass[:, None] * state.velocity, dim)
    return jnp.sum(state.angular_momentum + orbital, axis=0)
