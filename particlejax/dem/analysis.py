"""Per-frame analysis of a DEM state: contact list, Love-Weber stress, fabric, coordination, porosity,
polar force distributions, force PDFs, compressive/tensile counts (Zhang & Konietzky 2025, seed figs 2.11-2.15).

Conventions:

* **stress is compression-positive** (geomechanics): for a pair in compression
  ``sigma = f_n d n (x) n / V > 0``;
* the average (Love-Weber) stress is ``sigma = -(1/V) sum_p sum_c sym(r_c (x) f_c)``,
  summed over every particle p and each of its contacts c (arm r_c from the
  centre to the contact point, f_c the force on p).  With the wall contacts
  included (default) this equals the boundary traction average in static
  equilibrium without body forces (divergence theorem) up to O(u/H): a wall's
  contact point sits at R - u/2, u/2 inside the wall plane, so the sum spans
  H + u of a box of height H (two spheres between floor and lid: 1.0103 F/A,
  = (H + u)/H); without them it is the pair form ``(1/V) sum_pairs f (x) l``
  with branch vector l;
* normal contact forces are compression-positive, bond normal forces tension-positive;
* the fabric tensor is ``F = <n (x) n>`` over particle-particle contacts, its
  deviator ``a = c_d (F - I/d)`` with c_2 = 4, c_3 = 15/2 (so that the normal
  density is ``E(n) ~ 1 + a : n n``, Rothenburg & Bathurst 1989; Ouadfel &
  Rothenburg 2001), and the scalar anisotropy ``sqrt(c a:a)`` with c = 1/2 (2D),
  3/2 (3D) -- it equals ``a`` of ``E(theta) = (1 + a cos 2(theta - theta_a)) / 2 pi`` in 2D.

Everything here is host-side numpy on concrete states (it runs on saved
frames), except :func:`love_weber_stress_jax`, which is differentiable.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_integer, check_range
from particlejax.dem.contact import contact_response, spin_velocity
from particlejax.dem.params import split
from particlejax.dem.state import DEMState, Walls


def _contact_view(state: DEMState) -> DEMState:
    """The state without the fields the contact forces do not read (bonds, servo, meshes, membrane, rolling), so that
    the jitted force kernels below compile once per scene shape whichever of those a frame carries."""
    return dataclasses.replace(state, bonds=None, servo=None, meshes=None, membrane=None, rolling=None, wall_rolling=None)


def _slot_forces(state: DEMState, params):
    """Per neighbour slot: touching, normal (i -> j), f_n (compression > 0), normal/tangential force on i, arm_i, j."""
    return _slot_forces_jit(_contact_view(state), params)


@jax.jit  # eagerly: ~60 small compiles on the first call and ~50 ms per call after (80 discs)
def _slot_forces_jit(state: DEMState, params):
    from particlejax.dem.step import _current_spin, _current_velocity, _minimum_image, _pair_effective_mass

    contact = split(params)[0]
    config = state.config
    n = state.n_particles
    idx = state.neighbors.idx
    valid = idx < n
    j = jnp.minimum(idx, n - 1)
    x = state.position.T
    dx = _minimum_image(x[:, j] - x[:, :, None], config)
    dist2 = jnp.sum(dx * dx, axis=0)
    ri, rj = state.radius[:, None], state.radius[j]
    reach = ri + rj
    touching = valid & (dist2 < reach * reach)
    dist = jnp.sqrt(jnp.where(touching, dist2, 1.0))
    normal = jnp.where(touching, dx / dist, 0.0)
    overlap = jnp.where(touching, reach - dist, 0.0)
    arm_i = (ri - 0.5 * overlap) * normal
    arm_j = -(rj - 0.5 * overlap) * normal
    v = _current_velocity(state).T
    vel_i, vel_j = v[:, :, None], v[:, j]
    if config.rotation:
        w = _current_spin(state)
        w = w.T if config.dim == 3 else w
        vel_i = vel_i + spin_velocity(w[:, :, None] if config.dim == 3 else w[:, None], arm_i)
        vel_j = vel_j + spin_velocity(w[:, j] if config.dim == 3 else w[j], arm_j)
    # m* as the step's (step._pair_effective_mass): a moving particle's own mass against a fully fixed partner
    f_normal, f_tangent, _ = contact_response(contact, config.damping, normal, overlap, touching, vel_j - vel_i,
                                              _pair_effective_mass(state, j), ri * rj / reach, state.shear, state.dt)
    f_n = -jnp.sum(f_normal * normal, axis=0)
    return touching, normal, f_n, f_normal, f_tangent, arm_i, dx, j


def contact_list(state: DEMState, params) -> dict[str, np.ndarray]:
    """Particle-particle contacts, each pair once (i < j), as host arrays.

    Keys: ``i``, ``j`` (M,); ``point`` (M, dim) contact point; ``normal`` (M, dim) unit i -> j;
    ``branch`` (M, dim) x_j - x_i (minimum image); ``normal_force`` (M,) magnitude, compression > 0;
    ``force`` (M, dim) total contact force on j (normal + shear); ``shear_force`` (M, dim) on j.
    """
    touching, normal, f_n, f_normal, f_tangent, arm_i, dx, j = (np.asarray(a) for a in _slot_forces(state, params))
    n = state.n_particles
    i_idx = np.broadcast_to(np.arange(n)[:, None], j.shape)
    keep = touching & (i_idx < j)
    a, k = np.nonzero(keep)
    pos = np.asarray(state.position)
    out = {
        "i": a,
        "j": j[a, k],
        "normal": normal[:, a, k].T,
        "branch": dx[:, a, k].T,
        "point": pos[a] + arm_i[:, a, k].T,
        "normal_force": f_n[a, k],
        "force": -(f_normal + f_tangent)[:, a, k].T,
        "shear_force": -f_tangent[:, a, k].T,
    }
    return out


@jax.jit
def _wall_slot_forces(state: DEMState, params):
    """Per (particle, wall): touching, normal (into the particle), normal/tangential force on it, arm (as _slot_forces)."""
    from particlejax.dem.step import _current_spin, _current_velocity

    contact = split(params)[0]
    config = state.config
    walls = state.walls
    x = state.position.T[:, :, None]
    wn = walls.normal.T[:, None, :]
    gap = jnp.sum((x - walls.point.T[:, None, :]) * wn, axis=0)
    radius = state.radius[:, None]
    touching = gap < radius
    overlap = jnp.where(touching, radius - gap, 0.0)
    normal = jnp.broadcast_to(-wn, (config.dim,) + gap.shape)
    arm = (radius - 0.5 * overlap) * normal
    vel = jnp.broadcast_to(_current_velocity(state).T[:, :, None], normal.shape)
    if config.rotation:
        w = _current_spin(state)
        vel = vel + spin_velocity(w.T[:, :, None] if config.dim == 3 else w[:, None], arm)
    f_normal, f_tangent, _ = contact_response(contact, config.damping, normal, overlap, touching,
                                              walls.velocity.T[:, None, :] - vel, jnp.broadcast_to(state.mass[:, None], gap.shape),
                                              jnp.broadcast_to(radius, gap.shape), state.wall_shear, state.dt)
    return touching, normal, f_normal, f_tangent, arm


def wall_contact_list(state: DEMState, params) -> dict[str, np.ndarray]:
    """Particle-wall contacts: ``particle``, ``wall``, ``point``, ``force`` (on the particle), ``normal_force``."""
    if state.walls is None:
        return {k: np.zeros((0,) + s) for k, s in (("particle", ()), ("wall", ()), ("point", (state.config.dim,)),
                                                     ("force", (state.config.dim,)), ("normal_force", ()))}
    touching, normal, f_normal, f_tangent, arm = (np.asarray(a) for a in _wall_slot_forces(_contact_view(state), params))
    p, w_idx = np.nonzero(touching)
    return {
        "particle": p,
        "wall": w_idx,
        "point": np.asarray(state.position)[p] + arm[:, p, w_idx].T,
        "force": (f_normal + f_tangent)[:, p, w_idx].T,
        "normal_force": -np.einsum("dm,dm->m", f_normal[:, p, w_idx], normal[:, p, w_idx]),
    }


def mesh_contact_list(state: DEMState, params) -> dict[str, np.ndarray]:
    """Particle-mesh contacts: ``particle``, ``triangle`` (element id), ``point`` (at the lever r - u/2 from the
    centre, as :func:`wall_contact_list`'s), ``force`` (on the particle), ``normal_force`` (compression > 0)."""
    dim = state.config.dim
    if state.meshes is None:
        return {k: np.zeros((0,) + s) for k, s in (("particle", ()), ("triangle", ()), ("point", (dim,)),
                                                     ("force", (dim,)), ("normal_force", ()))}
    from particlejax.dem.mesh import mesh_contacts

    history = state.meshes.history
    *_, info = mesh_contacts(state, split(params)[0], history, details=True)
    active = np.asarray(info["active"])
    p, slot = np.nonzero(active)
    x = np.asarray(state.position)[p]
    q = np.asarray(info["point"])[p, slot]
    dist = np.linalg.norm(q - x, axis=-1)
    radius = np.asarray(state.radius)[p]
    lever = radius - 0.5 * (radius - dist)  # r - u/2 with the overlap u = r - dist
    force = np.asarray(info["normal_force"])[:, p, slot].T
    if info["tangential_force"] is not None:
        force = force + np.asarray(info["tangential_force"])[:, p, slot].T
    return {"particle": p, "triangle": np.asarray(state.meshes.candidates)[p, slot],
            "point": x + lever[:, None] * np.asarray(info["normal"])[p, slot],
            "force": force, "normal_force": np.asarray(info["normal_force_magnitude"])[p, slot]}


def bond_list(state: DEMState, params) -> dict[str, np.ndarray]:
    """Intact bonds: ``i``, ``j``, ``normal`` (i -> j), ``normal_force`` (tension > 0), ``shear_force`` (on j)."""
    if state.bonds is None:
        return {"i": np.zeros(0, int), "j": np.zeros(0, int), "normal": np.zeros((0, state.config.dim)),
                "normal_force": np.zeros(0), "shear_force": np.zeros((0, state.config.dim))}
    from particlejax.dem.bonds import bond_table

    t = bond_table(state, params)
    keep = t["intact"]
    return {"i": t["first"][keep], "j": t["second"][keep], "normal": t["normal"][keep],
            "normal_force": t["normal_force"][keep], "shear_force": -t["shear_force"][keep]}


def box_volume(walls: Walls) -> float:
    """Volume (area in 2D) enclosed by axis-aligned box walls (pairs of opposite normals on each axis)."""
    point, normal = np.asarray(walls.point), np.asarray(walls.normal)
    dim = point.shape[1]
    volume = 1.0
    for axis in range(dim):
        lo = [w for w in range(len(point)) if normal[w, axis] > 0.999]
        hi = [w for w in range(len(point)) if normal[w, axis] < -0.999]
        if len(lo) != 1 or len(hi) != 1:
            raise ParameterError(f"box_volume needs exactly one lower and one upper wall on axis {axis}")
        volume *= point[hi[0], axis] - point[lo[0], axis]
    return float(volume)


def love_weber_stress(state: DEMState, params, volume: float | None = None, include_walls: bool = True,
                      include_bonds: bool = True) -> np.ndarray:
    """Average stress tensor (dim, dim), compression-positive (module doc); ``volume`` defaults to the box walls'.

    A clump sample (a :class:`~particlejax.dem.clumps.ClumpState`) sums its pebbles' contacts with branch
    vectors and wall arms from the bodies' centres of mass: a rigid body's contacts share one reference
    point, and the pebble centres would leave out the forces the pebbles of a clump exert on each other."""
    from particlejax.dem.clumps import ClumpState

    centre = None
    if isinstance(state, ClumpState):
        centre = np.asarray(state.position)[np.asarray(state.body)]
        state = state.pebbles
    if volume is None:
        if state.walls is None:
            if not state.config.periodic:
                raise ParameterError("volume is required without box walls or a periodic box")
            volume = float(np.prod(state.config.box))
        else:
            volume = box_volume(state.walls)
    if not volume > 0:
        raise ParameterError(f"volume must be > 0; got {volume}")
    pos = np.asarray(state.position) if centre is None else centre

    def branch_of(i, j):
        branch = pos[j] - pos[i]
        if state.config.periodic:
            box = np.asarray(state.config.box)
            branch -= box * np.round(branch / box)
        return branch

    c = contact_list(state, params)
    # pair form: f on j times branch l = x_j - x_i, compression positive
    sigma = np.einsum("ma,mb->ab", c["force"], c["branch"] if centre is None else branch_of(c["i"], c["j"]))
    if include_bonds and state.bonds is not None:
        b = bond_list(state, params)
        f_on_j = -b["normal_force"][:, None] * b["normal"] + b["shear_force"]
        sigma += np.einsum("ma,mb->ab", f_on_j, branch_of(b["i"], b["j"]))
    if include_walls:
        # plane walls and mesh walls alike: the boundary tractions (a mesh container's were left out, half the
        # stress of a two-disc column between polyline floor and lid)
        for w in ([wall_contact_list(state, params)] if state.walls is not None else []) + \
                 ([mesh_contact_list(state, params)] if state.meshes is not None else []):
            arm = w["point"] - pos[w["particle"]]
            sigma -= np.einsum("ma,mb->ab", w["force"], arm)
    sigma = sigma / volume
    return 0.5 * (sigma + sigma.T)


def love_weber_stress_jax(state: DEMState, params, volume) -> jax.Array:
    """Differentiable pair-form Love-Weber stress (particle-particle contacts only, every pair counted once)."""
    touching, normal, f_n, f_normal, f_tangent, arm_i, dx, j = _slot_forces(state, params)
    f_on_j = -(f_normal + f_tangent)
    sigma = 0.5 * jnp.einsum("anm,bnm->ab", jnp.where(touching, f_on_j, 0.0), dx)  # each pair is listed twice
    return 0.5 * (sigma + sigma.T) / volume


def _anisotropy_scalar(dev: np.ndarray) -> float:
    dim = dev.shape[0]
    return float(math.sqrt((0.5 if dim == 2 else 1.5) * np.sum(dev * dev)))


def fabric(normals: np.ndarray, weights: np.ndarray | None = None) -> dict[str, np.ndarray | float]:
    """Fabric tensor of ``normals`` (M, dim; normalised to unit length), its deviator and scalar anisotropy (module doc).

    With ``weights`` (e.g. normal forces) this is the weighted tensor
    ``sum w n n / sum w``, whose anisotropy (minus the geometric one) is the
    normal-force anisotropy a_n of fig. 2.14.
    """
    normals = np.asarray(normals, float)
    if normals.ndim != 2 or normals.shape[0] == 0:
        raise ParameterError("fabric needs at least one contact normal, as an (M, dim) array")
    dim = normals.shape[1]
    # unit normals: a direction only (a normal of length 2 gave trace 4)
    length = np.linalg.norm(normals, axis=1)
    if not np.all(np.isfinite(length)) or np.any(length == 0):
        raise ParameterError("fabric normals must be finite, non-zero vectors (they are normalised to unit length)")
    normals = normals / length[:, None]
    w = np.ones(len(normals)) if weights is None else np.asarray(weights, float)
    if w.shape != (len(normals),):
        raise ParameterError(f"fabric weights must have shape ({len(normals)},) (one per normal); got shape {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:  # all-zero weights gave a NaN tensor
        raise ParameterError(f"fabric weights must be >= 0 with a positive sum (finite); got sum {w.sum():g}, "
                             f"smallest {w.min():g}")
    tensor = np.einsum("m,ma,mb->ab", w, normals, normals) / w.sum()
    dev = (4.0 if dim == 2 else 7.5) * (tensor - np.eye(dim) / dim)
    evals, evecs = np.linalg.eigh(dev)
    major = evecs[:, -1]
    return {"tensor": tensor, "deviator": dev, "anisotropy": _anisotropy_scalar(dev),
            "principal_direction": major, "principal_angle": float(math.atan2(major[1], major[0]) % math.pi)}


def coordination_number(state: DEMState, params, include_bonds: bool = False) -> dict[str, float]:
    """Z = 2 N_c / N_p and the mechanical coordination number over the non-rattlers.

    N_c counts particle-particle contacts.  A rattler has fewer than 2 contacts with walls and non-rattlers;
    its removal can make a neighbour a rattler, so it is repeated until none is left.  Wall contacts count
    for this test (a disc held between a floor and a neighbour carries load), not in Z or the mechanical Z.
    Before, walls were left out and one pass was made: a loaded column of discs between floor and lid had
    "2 rattlers" and a mechanical Z of 0, and a disc whose only partners were rattlers stayed active."""
    c = contact_list(state, params)
    pairs = {(int(a), int(b)) for a, b in zip(c["i"], c["j"])}
    if include_bonds and state.bonds is not None:
        b = bond_list(state, params)
        pairs |= {(int(min(a, q)), int(max(a, q))) for a, q in zip(b["i"], b["j"])}
    n = state.n_particles
    z = 2.0 * len(pairs) / n
    on_walls = np.bincount(wall_contact_list(state, params)["particle"].astype(int), minlength=n)
    active = np.ones(n, bool)
    while True:
        count = on_walls.copy()
        for a, b in pairs:
            if active[a] and active[b]:
                count[a] += 1
                count[b] += 1
        still = active & (count >= 2)
        if np.array_equal(still, active):
            break
        active = still
    # mechanical: contacts between non-rattlers only
    mech_pairs = [(a, b) for a, b in pairs if active[a] and active[b]]
    z_m = 2.0 * len(mech_pairs) / max(int(active.sum()), 1)
    return {"coordination": z, "mechanical_coordination": z_m, "rattlers": int((~active).sum()), "contacts": len(pairs)}


def porosity(state: DEMState, volume: float | None = None) -> float:
    """1 - (volume of the particles) / ``volume`` (default: the box walls' or the periodic box's; required
    otherwise).

    A clump sample (:class:`~particlejax.dem.clumps.ClumpState`) counts each clump's own solid volume
    (``state.volume``: the union of its overlapping pebbles), not the pebbles' sum."""
    from particlejax.dem.clumps import ClumpState

    clump_volume = None
    if isinstance(state, ClumpState):
        clump_volume = np.asarray(state.volume, float)
        state = state.pebbles
    if volume is None:
        if state.walls is None and not state.config.periodic:
            # as love_weber_stress: config.box is only the neighbour grid's extent in free space (two discs
            # gave 0.21 from a grid box of 2 x 1)
            raise ParameterError("volume is required without box walls or a periodic box")
        volume = box_volume(state.walls) if state.walls is not None else float(np.prod(state.config.box))
    check_range("volume", volume, 0.0, None, low_inclusive=False)
    if clump_volume is not None:
        return float(1.0 - np.sum(clump_volume) / volume)
    r = np.asarray(state.radius, float)
    solid = np.sum(4.0 / 3.0 * np.pi * r**3) if state.config.dim == 3 else np.sum(np.pi * r**2)
    return float(1.0 - solid / volume)


def polar_distribution(normals: np.ndarray, forces: np.ndarray, bins: int = 36) -> dict[str, np.ndarray]:
    """2D (or the x-y projection in 3D): mean normal force and contact count per direction bin over [0, 2 pi).

    Each contact counts in both directions (n and -n), as in the rose diagrams of figs. 2.11-2.12.
    """
    check_integer("bins", bins, 1)
    normals = np.asarray(normals, float)
    forces = np.asarray(forces, float)
    angles = np.concatenate([np.arctan2(normals[:, 1], normals[:, 0]), np.arctan2(-normals[:, 1], -normals[:, 0])]) % (2 * np.pi)
    f = np.concatenate([forces, forces])
    edges = np.linspace(0.0, 2 * np.pi, bins + 1)
    count, _ = np.histogram(angles, edges)
    total, _ = np.histogram(angles, edges, weights=f)
    mean = np.where(count > 0, total / np.maximum(count, 1), 0.0)
    return {"angle": 0.5 * (edges[1:] + edges[:-1]), "edges": edges, "count": count, "mean_force": mean}


def force_pdf(forces: np.ndarray, bins: int = 40, max_ratio: float = 5.0) -> dict[str, np.ndarray]:
    """PDF of normalised normal forces f / <f> (fig. 2.13), as a density over [0, max_ratio]."""
    forces = np.asarray(forces, float)
    forces = forces[forces > 0]
    if forces.size == 0:
        raise ParameterError("force_pdf needs at least one positive normal force")
    ratio = forces / forces.mean()
    density, edges = np.histogram(ratio, bins=bins, range=(0.0, max_ratio), density=True)
    return {"ratio": 0.5 * (edges[1:] + edges[:-1]), "edges": edges, "density": density, "mean_force": forces.mean()}


def _sample_only(lst: dict[str, np.ndarray], state: DEMState) -> dict[str, np.ndarray]:
    """With a membrane (``membrane.py``), keep the pairs between sample particles (membrane contacts are boundary)."""
    if state.membrane is None:
        return lst
    n_s = state.membrane.sample_count
    keep = (lst["i"] < n_s) & (lst["j"] < n_s)
    return {k: v[keep] for k, v in lst.items()}


def contact_counts(state: DEMState, params) -> dict[str, int]:
    """Compressive contacts (touching pairs with f_n > 0 and bonds in compression) and tensile ones (bonds in tension), fig. 2.15.

    With a membrane, pairs between sample particles only."""
    c = _sample_only(contact_list(state, params), state)
    b = _sample_only(bond_list(state, params), state)
    compressive = int(np.sum(c["normal_force"] > 0)) + int(np.sum(b["normal_force"] < 0))
    tensile = int(np.sum(b["normal_force"] > 0))
    return {"compressive": compressive, "tensile": tensile, "contacts": int(len(c["i"])), "bonds": int(len(b["i"]))}


def frame_statistics(state: DEMState, params, volume: float | None = None) -> dict:
    """Everything above for one frame (the biaxial example stores this per saved frame).

    With a membrane (``membrane.py``): the sample's stress (:func:`particlejax.dem.membrane.sample_stress`) and
    fabric, forces and counts of the sample-sample pairs; the coordination number counts every particle."""
    c = _sample_only(contact_list(state, params), state)
    if state.membrane is not None:
        from particlejax.dem.membrane import sample_stress

        stress = sample_stress(state, params, volume)
    else:
        stress = love_weber_stress(state, params, volume)
    out = {"stress": stress, "counts": contact_counts(state, params), "coordination": coordination_number(state, params)}
    if len(c["i"]):
        out["fabric"] = fabric(c["normal"])
        # float64: 1e-300 (no force anywhere: the geometric fabric) vanishes in float32, and the weights with it
        weighted = fabric(c["normal"], np.maximum(np.asarray(c["normal_force"], np.float64), 0.0) + 1e-300)
        out["force_anisotropy"] = weighted["anisotropy"]
        out["polar"] = polar_distribution(c["normal"], c["normal_force"])
        out["pdf"] = force_pdf(c["normal_force"]) if np.any(c["normal_force"] > 0) else None
    return out


# -- figures ----------------------------------------------------------------


def plot_polar(data: dict, ax=None, label: str | None = None):
    """Rose diagram of the mean normal force per direction (figs. 2.11-2.12); returns the axes."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(subplot_kw={"projection": "polar"})
    width = data["edges"][1] - data["edges"][0]
    ax.bar(data["angle"], data["mean_force"], width=width, alpha=0.6, label=label)
    ax.set_title("mean normal contact force by direction")
    return ax


def plot_pdf(data: dict, ax=None, label: str | None = None):
    """PDF of f_n / <f_n> on linear and log scales (fig. 2.13)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots()
    ax.semilogy(data["ratio"], np.where(data["density"] > 0, data["density"], np.nan), "o-", label=label)
    ax.set_xlabel("f_n / <f_n>")
    ax.set_ylabel("probability density")
    return ax


def plot_series(x: Sequence[float], series: dict[str, Sequence[float]], xlabel: str, ylabel: str, ax=None):
    """Line plot of named series (anisotropy vs strain, fig. 2.14; contact counts, fig. 2.15)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots()
    for name, y in series.items():
        ax.plot(x, y, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend()
    return ax
