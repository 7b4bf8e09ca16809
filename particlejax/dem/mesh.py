"""Mesh walls for DEM: triangle meshes (3D) and polylines (2D); finite, tessellated, possibly moving boundaries.

A mesh wall is a surface of triangles (loaded from STL/OBJ with trimesh, or
given as vertex and triangle arrays).  Like the plane walls of ``step.py`` it is
a partner of infinite mass and infinite radius: effective mass m, reduced
radius R (the particle's), the same contact laws (linear or Hertz-Mindlin),
the same shear history, Coulomb cap and moments.

Geometry (Ericson, *Real-Time Collision Detection*, §5.1.5): the closest point
of a triangle to the particle centre lies in one of seven Voronoi regions --
the face, one of three edges or one of three vertices.  The contact normal is
``(q - x) / |q - x|`` (from the centre x to the closest point q), the overlap
``R - |q - x|``; on a face that is the face normal, on an edge or a vertex it
points at the edge or the corner.

One contact per touching surface point (no double contact where triangles
share an edge or a vertex).  A particle's contact points must be the *local
minima* of its distance to the surface.  A face-region closest point always is
one.  An edge or vertex closest point q of triangle t is one only if no other
triangle containing that edge or vertex is closer to the centre (every
triangle of the feature's star then has q as its closest point).  So, per
particle:

1. an edge/vertex contact is dropped ("shadowed") when a candidate triangle
   that contains the same edge (both end vertices) or vertex has a strictly
   closer point that is a different point;
2. contacts whose closest points coincide (within ``MERGE_TOLERANCE`` R) are
   one contact, kept once (the closest, ties to the first candidate slot):
   two triangles sharing an edge report the same edge point.  "Closest" is
   decided by ``d_k^2 - d_l^2 = (q_l - q_k) . (2x - q_k - q_l)``, computed from
   the small difference of the points: float32 distances themselves cannot
   tell a face point from an edge point 1e-4 R beside it, and picking the
   edge point would tilt the normal.

Comparing points (not distances) makes rule 1 robust in float32: q_l is the
projection of the centre onto the convex triangle l, which contains q_k, so
d_k^2 - d_l^2 >= |q_k - q_l|^2 >= (1e-2 R)^2 for distinct points, far above
rounding.  A sphere rolling across a flat tessellated floor thus always feels
exactly one contact: a face contact, or one edge/vertex contact while its
centre is above the shared edge or vertex.

Shear history lives per candidate slot, keyed by triangle id (remapped by
triangle id when the candidate list is rebuilt).  When a contact moves to an
adjacent triangle (rolling over a shared edge: face of A -> edge -> face of B),
the new slot has no history yet: it inherits the history of the contacts that
just ended on triangles sharing a vertex with it (split evenly between the
receivers), so the tangential spring is continuous across the tessellation.

Candidates: per particle the ``capacity`` nearest triangles within R + skin
(skin = the neighbour-list skin), rebuilt when particle plus mesh displacement
since the last build exceeds skin/2 (the neighbour list's criterion); the
build is dense over triangles (O(N T), batched).  More triangles in reach than
``capacity`` sets the sticky overflow flag; ``core.runner.run`` then grows the
list through ``DEMState.reallocated`` and redoes the chunk.

Motion: each mesh moves rigidly with a prescribed linear velocity and angular
velocity about its centre (the centre moves with the linear velocity); the
wall velocity at a contact point q is ``v + omega x (q - centre)``.
Velocities are leaves of the state (``state.meshes.velocity``), so a scene can
change them between runs (``dataclasses.replace``) without recompiling.

2D (discs): a mesh wall is a polyline, segments between shared vertices
(:func:`polyline_wall`, :func:`segment_wall`).  The closest point of a
segment lies in its interior (the "face" region) or at one of its two end
vertices; the same local-minimum rules give one contact where two segments
meet at a vertex.  Rotation in 2D is a scalar angular velocity about z.

Rolling resistance (``DEMParams(rolling=...)``): the rolling moment of
``rolling.rolling_response`` per candidate slot, its history kept in
``MeshWalls.rolling`` and carried like the shear history (remapped by element
id, handed across seams).  The relative spin is the mesh's angular velocity
minus the particle's.  Details and verification: docs/dem_mesh.md.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_range, pytree_dataclass, static_field
from particlejax.core.validation import is_real_number

# Contact points closer than this fraction of the particle radius are one contact.
MERGE_TOLERANCE = 1e-2

# Region codes of closest_point_on_triangle.
FACE, VERTEX_A, VERTEX_B, VERTEX_C, EDGE_AB, EDGE_BC, EDGE_CA = range(7)
# Which triangle corners (0, 1, 2) span each region's feature (face: none, vertex: twice the same).
_FEATURE_CORNERS = np.array([[-1, -1], [0, 0], [1, 1], [2, 2], [0, 1], [1, 2], [2, 0]], np.int32)


# -- geometry -----------------------------------------------------------------------------

def _dot(u, v):
    return jnp.sum(u * v, axis=-1)


def closest_point_on_triangle(p: jax.Array, a: jax.Array, b: jax.Array, c: jax.Array):
    """Closest point of triangle abc to p, and its Voronoi region (Ericson §5.1.5).

    Arrays broadcast with a trailing axis of 3.  Returns ``(q, region)``, region
    one of FACE, VERTEX_A/B/C, EDGE_AB/BC/CA.  Smooth (differentiable) in p and
    the vertices within each region; every division is by a squared edge length
    or the squared doubled area, so gradients stay finite for non-degenerate
    triangles.
    """
    ab, ac, bc = b - a, c - a, c - b
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    # d1 - d3 = |ab|^2, d2 - d6 = |ac|^2, (d4 - d3) + (d5 - d6) = |bc|^2, va + vb + vc = |ab x ac|^2.
    t_ab = d1 / _dot(ab, ab)
    t_ac = d2 / _dot(ac, ac)
    t_bc = (d4 - d3) / _dot(bc, bc)
    area2 = va + vb + vc
    area2 = jnp.where(area2 > 0, area2, 1.0)
    v, w = vb / area2, vc / area2
    conditions = [
        (d1 <= 0) & (d2 <= 0),  # vertex A
        (d3 >= 0) & (d4 <= d3),  # vertex B
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge AB
        (d6 >= 0) & (d5 <= d6),  # vertex C
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge AC
        (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),  # edge BC
    ]
    regions = [VERTEX_A, VERTEX_B, EDGE_AB, VERTEX_C, EDGE_CA, EDGE_BC]
    points = [
        jnp.broadcast_to(a, jnp.broadcast_shapes(a.shape, p.shape)),
        jnp.broadcast_to(b, jnp.broadcast_shapes(b.shape, p.shape)),
        a + t_ab[..., None] * ab,
        jnp.broadcast_to(c, jnp.broadcast_shapes(c.shape, p.shape)),
        a + t_ac[..., None] * ac,
        b + t_bc[..., None] * bc,
    ]
    q = a + v[..., None] * ab + w[..., None] * ac
    region = jnp.full(v.shape, FACE, jnp.int32)
    # Ericson tests the regions in this order and returns at the first hit: apply in reverse.
    for cond, reg, point in reversed(list(zip(conditions, regions, points))):
        q = jnp.where(cond[..., None], point, q)
        region = jnp.where(cond, reg, region)
    return q, region


def closest_point_on_segment(p: jax.Array, a: jax.Array, b: jax.Array):
    """Closest point of segment ab to p, and its region: FACE (interior), VERTEX_A or VERTEX_B.

    Arrays broadcast with a trailing axis of 2 (or 3).  Smooth in p and the end
    points within each region (the only division is by the squared length).
    """
    ab = b - a
    t = _dot(p - a, ab) / _dot(ab, ab)
    shape = jnp.broadcast_shapes(a.shape, p.shape)
    q = a + t[..., None] * ab
    q = jnp.where((t >= 1.0)[..., None], jnp.broadcast_to(b, shape), q)
    q = jnp.where((t <= 0.0)[..., None], jnp.broadcast_to(a, shape), q)
    region = jnp.where(t <= 0.0, VERTEX_A, jnp.where(t >= 1.0, VERTEX_B, FACE)).astype(jnp.int32)
    return q, region


def _closest_point_on_element(p, corners):
    """corners (..., k, dim): k = 3 a triangle, k = 2 a segment."""
    if corners.shape[-2] == 2:
        return closest_point_on_segment(p, corners[..., 0, :], corners[..., 1, :])
    return closest_point_on_triangle(p, corners[..., 0, :], corners[..., 1, :], corners[..., 2, :])


# -- host-side description ---------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MeshSpec:
    """A validated mesh wall and its prescribed rigid motion (host side, numpy).

    Attributes:
      vertices: (V, 3) float64 vertex coordinates in 3D, (V, 2) in 2D (duplicates merged: elements share vertices).
      triangles: the elements: (T, 3) int vertex indices of triangles in 3D, (T, 2) of segments in 2D.
      velocity: (dim,) linear velocity of the whole mesh.
      angular_velocity: (3,) angular velocity about ``centre`` in 3D, a scalar (about z) in 2D.
      centre: (dim,) centre of rotation at t = 0 (moves with ``velocity``).
      name: label used in error messages.
      rolling: set by ``dem.init`` (through :func:`check_supported`) when the scene has rolling
        resistance, so that :func:`make_mesh_walls` allocates the rolling-moment history.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    centre: np.ndarray
    name: str = "mesh"
    rolling: bool = False

    @property
    def dim(self) -> int:
        return int(self.vertices.shape[1])

    @property
    def segments(self) -> np.ndarray:
        """The (T, 2) segments of a 2D polyline wall (the same array as ``triangles``)."""
        return self.triangles


def _vector3(name: str, value, default, dim: int = 3) -> np.ndarray:
    arr = np.asarray(default if value is None else value, dtype=float)
    if arr.shape != (dim,) or not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be a finite {dim}-vector; got {value!r}")
    return arr


def _cells(cells) -> tuple[int, int]:
    """Two whole numbers >= 1 (int() made (2.5, 3.9) 2 x 3 cells and True one)."""
    if np.ndim(cells) != 1 or len(cells) != 2 or not all(
            isinstance(c, (int, np.integer)) and not isinstance(c, (bool, np.bool_)) and c >= 1 for c in cells):
        raise ParameterError(f"cells must be two integers >= 1; got {cells!r}")
    return int(cells[0]), int(cells[1])


def mesh_wall(vertices, triangles, *, velocity=None, angular_velocity=None, centre=None,
              name: str = "mesh", min_area_fraction: float = 1e-10) -> MeshSpec:
    """A mesh wall from (V, 3) vertices and (T, 3) triangle vertex indices, validated.

    Refuses (ParameterError): an empty mesh, non-finite vertices, indices out of
    [0, V), and degenerate triangles (area <= ``min_area_fraction`` times the
    squared longest edge of that triangle: zero-area faces have no normal).
    Coincident vertices are merged (trimesh ``merge_vertices``) so that
    neighbouring triangles share vertex ids, which the no-double-contact rule needs.
    """
    # a negative or NaN fraction switched the degenerate-face check off (no comparison is true)
    check_range(f"{name}: min_area_fraction", min_area_fraction, 0.0, 1.0, high_inclusive=False)
    try:
        v = np.asarray(vertices, dtype=float)
        t = np.asarray(triangles)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name}: vertices must be (V, 3) numbers and triangles (T, 3) integers ({exc})") from None
    if v.ndim == 2 and v.shape[1] == 2:
        raise ParameterError(f"{name}: vertices are 2D ({v.shape}); a 2D mesh wall is a polyline: use polyline_wall or segment_wall")
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ParameterError(f"{name}: vertices must have shape (V, 3) with V >= 3; got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] < 1:
        raise ParameterError(f"{name}: triangles must have shape (T, 3) with T >= 1 (an empty mesh has no wall); got {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        if not np.all(np.asarray(t, float) == np.round(np.asarray(t, float))):
            raise ParameterError(f"{name}: triangles must hold integer vertex indices")
        t = t.astype(np.int64)
    if not np.all(np.isfinite(v)):
        bad = int(np.argmax(~np.all(np.isfinite(v), axis=1)))
        raise ParameterError(f"{name}: vertices must be finite; vertex {bad} is {v[bad]}")
    if t.min() < 0 or t.max() >= v.shape[0]:
        raise ParameterError(f"{name}: triangle vertex indices must lie in [0, {v.shape[0] - 1}]; got [{t.min()}, {t.max()}]")
    def check_areas(v, t, after_merge=""):
        a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
        area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        longest = np.max(np.stack([np.sum((b - a) ** 2, 1), np.sum((c - b) ** 2, 1), np.sum((a - c) ** 2, 1)]), axis=0)
        degenerate = area2 <= min_area_fraction * np.maximum(longest, np.finfo(float).tiny)
        if np.any(degenerate):
            k = int(np.argmax(degenerate))
            raise ParameterError(
                f"{name}: triangle {k} (vertices {t[k].tolist()}) is degenerate{after_merge} (area {0.5 * area2[k]:.3g}; "
                f"allowed: area > {min_area_fraction:g} x longest edge^2 / 2); remove zero-area faces (trimesh: "
                "mesh.update_faces(mesh.nondegenerate_faces()))")

    check_areas(v, t)
    import trimesh

    merged = trimesh.Trimesh(vertices=v, faces=t, process=False)
    merged.merge_vertices()
    # trimesh merges vertices closer than ~1e-8 (absolute): a mesh that fine (5 nm in SI units) collapsed to a point
    check_areas(np.asarray(merged.vertices, float), np.asarray(merged.faces, np.int64),
                " once trimesh merged its vertices closer than ~1e-8 (its absolute tolerance: give the coordinates in "
                "larger units, e.g. micrometres instead of metres)")
    vel = _vector3("velocity", velocity, (0.0, 0.0, 0.0))
    omega = _vector3("angular_velocity", angular_velocity, (0.0, 0.0, 0.0))
    centre_arr = _vector3("centre", centre, np.asarray(merged.vertices).mean(axis=0))
    return MeshSpec(np.asarray(merged.vertices, float), np.asarray(merged.faces, np.int64), vel, omega, centre_arr, name)


def load_mesh(path, *, scale: float = 1.0, translate=(0.0, 0.0, 0.0), velocity=None, angular_velocity=None,
              centre=None) -> MeshSpec:
    """A mesh wall read from an STL/OBJ/PLY... file with trimesh (``trimesh.load(path, force="mesh")``)."""
    import trimesh

    # "2" and [1, 2, 3] raised raw numpy errors, a 2-vector translate a raw broadcasting one
    if not is_real_number(scale) or not (np.isfinite(scale) and scale > 0):
        raise ParameterError(f"scale must be a finite number > 0; got {scale!r}")
    offset = _vector3("translate", translate, (0.0, 0.0, 0.0))
    try:
        loaded = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ParameterError(f"mesh file {path}: could not be read by trimesh ({exc})") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))))
    if faces.size == 0:
        raise ParameterError(f"mesh file {path}: no triangles (an empty mesh has no wall)")
    vertices = np.asarray(loaded.vertices, float) * scale + offset
    return mesh_wall(vertices, faces, velocity=velocity, angular_velocity=angular_velocity, centre=centre, name=str(path))


def box_mesh(lower: Sequence[float], upper: Sequence[float], **motion) -> MeshSpec:
    """The closed surface of an axis-aligned box (12 triangles, trimesh.creation.box)."""
    import trimesh

    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if lower.shape != (3,) or upper.shape != (3,) or np.any(upper <= lower):
        raise ParameterError(f"box_mesh needs 3-vectors with upper > lower; got {lower} and {upper}")
    box = trimesh.creation.box(extents=upper - lower)
    box.apply_translation(0.5 * (lower + upper))
    return mesh_wall(box.vertices, box.faces, **motion)


def grid_mesh(lower: Sequence[float], upper: Sequence[float], cells: tuple[int, int] = (4, 4), *,
              alternate: bool = False, **motion) -> MeshSpec:
    """A flat rectangle z = lower[2] over [lower, upper] in x, y, split into cells[0] x cells[1] quads of two triangles.

    ``alternate`` flips the diagonal in every other quad (vertices with 4 and with 8 triangles around them)."""
    nx, ny = _cells(cells)
    lower, upper = _vector3("lower", lower, None), _vector3("upper", upper, None)
    if np.any(upper[:2] <= lower[:2]):
        raise ParameterError(f"grid_mesh needs upper > lower in x and y; got {lower} and {upper}")
    x = np.linspace(lower[0], upper[0], nx + 1)
    y = np.linspace(lower[1], upper[1], ny + 1)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    vertices = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, float(lower[2]))], axis=1)
    vid = lambda i, j: i * (ny + 1) + j  # noqa: E731
    tris = []
    for i in range(nx):
        for j in range(ny):
            a, b, c, d = vid(i, j), vid(i + 1, j), vid(i + 1, j + 1), vid(i, j + 1)
            if alternate and (i + j) % 2:
                tris += [[a, b, d], [b, c, d]]
            else:
                tris += [[a, b, c], [a, c, d]]
    return mesh_wall(vertices, np.array(tris), **motion)


def segment_wall(vertices, segments, *, velocity=None, angular_velocity=None, centre=None, name: str = "polyline",
                 min_length_fraction: float = 1e-10) -> MeshSpec:
    """A 2D mesh wall from (V, 2) vertices and (T, 2) segment vertex indices, validated.

    Refuses (ParameterError): an empty wall, non-finite vertices, indices out of
    [0, V), and degenerate segments (length <= ``min_length_fraction`` times the
    longest segment: a zero-length segment has no normal).  Exactly coincident
    vertices are merged, so that neighbouring segments share vertex ids (the
    one-contact-per-vertex rule needs it).  ``angular_velocity`` is a scalar (about z).
    """
    check_range(f"{name}: min_length_fraction", min_length_fraction, 0.0, 1.0, high_inclusive=False)  # NaN: no check
    try:
        v = np.asarray(vertices, dtype=float)
        t = np.asarray(segments)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name}: vertices must be (V, 2) numbers and segments (T, 2) integers ({exc})") from None
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 2:
        raise ParameterError(f"{name}: vertices must have shape (V, 2) with V >= 2; got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 2 or t.shape[0] < 1:
        raise ParameterError(f"{name}: segments must have shape (T, 2) with T >= 1 (an empty polyline has no wall); got {t.shape}")
    if not np.issubdtype(t.dtype, np.integer):
        if not np.all(np.asarray(t, float) == np.round(np.asarray(t, float))):
            raise ParameterError(f"{name}: segments must hold integer vertex indices")
        t = t.astype(np.int64)
    if not np.all(np.isfinite(v)):
        bad = int(np.argmax(~np.all(np.isfinite(v), axis=1)))
        raise ParameterError(f"{name}: vertices must be finite; vertex {bad} is {v[bad]}")
    if t.min() < 0 or t.max() >= v.shape[0]:
        raise ParameterError(f"{name}: segment vertex indices must lie in [0, {v.shape[0] - 1}]; got [{t.min()}, {t.max()}]")
    unique, inverse = np.unique(v, axis=0, return_inverse=True)
    t = inverse.reshape(-1)[t]
    length = np.linalg.norm(unique[t[:, 1]] - unique[t[:, 0]], axis=1)
    degenerate = length <= min_length_fraction * max(float(length.max()), np.finfo(float).tiny)
    if np.any(degenerate):
        k = int(np.argmax(degenerate))
        raise ParameterError(f"{name}: segment {k} (vertices {t[k].tolist()}) is degenerate (length {length[k]:.3g}; allowed: "
                             f"length > {min_length_fraction:g} x the longest segment); remove repeated points")
    vel = _vector3("velocity", velocity, (0.0, 0.0), dim=2)
    omega = np.asarray(0.0 if angular_velocity is None else angular_velocity, dtype=float)
    if omega.shape != () or not np.isfinite(omega):
        raise ParameterError(f"angular_velocity of a 2D wall must be a finite scalar (rad/s about z); got {angular_velocity!r}")
    centre_arr = _vector3("centre", centre, unique.mean(axis=0), dim=2)
    return MeshSpec(unique, t.astype(np.int64), vel, omega, centre_arr, name)


def polyline_wall(points, closed: bool = False, **kwargs) -> MeshSpec:
    """A 2D wall through ``points`` (P, 2): segments p0-p1, p1-p2, ... (and p_{P-1}-p0 when ``closed``).

    Keyword arguments as :func:`segment_wall` (velocity, angular_velocity, centre, name)."""
    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"points must be a (P, 2) array of numbers ({exc})") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
        raise ParameterError(f"points must have shape (P, 2) with P >= 2; got {pts.shape}")
    if closed and pts.shape[0] > 2 and np.array_equal(pts[0], pts[-1]):
        pts = pts[:-1]  # closing point repeated
    p = pts.shape[0]
    if closed and p < 3:
        raise ParameterError(f"a closed polyline needs P >= 3 distinct points; got {p}")
    segments = [[i, i + 1] for i in range(p - 1)] + ([[p - 1, 0]] if closed else [])
    return segment_wall(pts, np.asarray(segments), **kwargs)


def rectangle_polyline(lower: Sequence[float], upper: Sequence[float], cells: tuple[int, int] = (1, 1), **motion) -> MeshSpec:
    """The closed outline of the rectangle [lower, upper] (2D), its sides split into cells[0] x cells[1] segments."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if lower.shape != (2,) or upper.shape != (2,) or np.any(upper <= lower):
        raise ParameterError(f"rectangle_polyline needs 2-vectors with upper > lower; got {lower} and {upper}")
    nx, ny = _cells(cells)
    xs = np.linspace(lower[0], upper[0], nx + 1)
    ys = np.linspace(lower[1], upper[1], ny + 1)
    pts = ([[x, lower[1]] for x in xs[:-1]] + [[upper[0], y] for y in ys[:-1]]
           + [[x, upper[1]] for x in xs[::-1][:-1]] + [[lower[0], y] for y in ys[::-1][:-1]])
    return polyline_wall(pts, closed=True, **motion)


# -- state --------------------------------------------------------------------------------

@pytree_dataclass
class MeshWalls:
    """Mesh walls in the DEM state (``DEMState.meshes``); K meshes, T elements, V vertices.

    Elements are triangles in 3D and segments in 2D (the field keeps the name ``triangles``).

    Attributes:
      vertices: (V, dim) current vertex positions.
      body_vertices: (V, dim) vertices relative to their mesh centre in the mesh's initial orientation.
      triangles: (T, 3) int32 vertex ids of triangles (3D) or (T, 2) of segments (2D).
      triangle_mesh: (T,) int32 mesh of each element.
      vertex_mesh: (V,) int32 mesh of each vertex.
      centre: (K, dim) current centres of rotation.
      orientation: (K, dim, dim) rotation since t = 0.
      velocity: (K, dim) prescribed linear velocities.
      angular_velocity: (K, 3) (3D) or (K,) (2D, about z) prescribed angular velocities about the centres.
      candidates: (N, C) int32 candidate elements per particle (T: empty slot).
      history: (dim, N, C) tangential spring force per slot, or None without friction.
      reference_position: (N, dim) particle positions at the last candidate build.
      reference_vertices: (V, dim) vertex positions at the last build.
      reference_radius: (N,) particle radii at the last build (a grown radius triggers a rebuild, as a move does:
        radius expansion in sample preparation had kept a stale list and missed the mesh).
      overflow: sticky bool: more than C triangles were in reach of a particle.
      max_count: largest number of triangles in reach seen (sizes the reallocation).
      rolling: (3, N, C) (3D) or (1, N, C) (2D) rolling moment per slot, or None without rolling resistance.
      skin: static; candidates are the elements within radius + skin.
    """

    vertices: jax.Array
    body_vertices: jax.Array
    triangles: jax.Array
    triangle_mesh: jax.Array
    vertex_mesh: jax.Array
    centre: jax.Array
    orientation: jax.Array
    velocity: jax.Array
    angular_velocity: jax.Array
    candidates: jax.Array
    history: jax.Array | None
    reference_position: jax.Array
    reference_vertices: jax.Array
    reference_radius: jax.Array
    overflow: jax.Array
    max_count: jax.Array
    rolling: jax.Array | None = None
    skin: float = static_field(0.0)

    @property
    def n_triangles(self) -> int:
        return self.triangles.shape[0]

    @property
    def dim(self) -> int:
        return self.vertices.shape[1]

    @property
    def capacity(self) -> int:
        return self.candidates.shape[1]


@pytree_dataclass
class MeshHistory:
    """Shear and rolling histories returned together by :func:`mesh_contacts` when the scene has rolling
    resistance; :func:`advance` stores them back into ``MeshWalls.history`` and ``MeshWalls.rolling``."""

    shear: jax.Array | None
    rolling: jax.Array


def _triangle_distances(position, radius, vertices, triangles):
    """(N, T) distances from centres to elements (triangles or segments) minus the radius (surface gap)."""
    corners = vertices[triangles]  # (T, k, dim)

    def one(args):
        x, r = args
        q, _ = _closest_point_on_element(x[None, :], corners)
        return jnp.sqrt(_dot(q - x[None, :], q - x[None, :])) - r

    return jax.lax.map(one, (position, radius), batch_size=min(64, position.shape[0]))


def build_candidates(position, radius, vertices, triangles, skin: float, capacity: int):
    """(candidates (N, C), count (N,)): the C nearest triangles with gap < skin per particle."""
    t = triangles.shape[0]
    gap = _triangle_distances(position, radius, vertices, triangles)
    within = gap < skin
    count = jnp.sum(within, axis=1)
    score = jnp.where(within, -gap, -jnp.inf)
    _, idx = jax.lax.top_k(score, capacity)
    keep = jnp.take_along_axis(within, idx, axis=1)
    # Sorted by triangle id within the row: a stable slot order for the duplicate rule.
    idx = jnp.sort(jnp.where(keep, idx, t).astype(jnp.int32), axis=1)
    return idx, count


def remap_mesh_history(history, old_idx, new_idx, n_triangles: int):
    """Carry per-slot history from the old candidate slots to the new ones, matched by triangle id."""
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n_triangles)
    return jnp.einsum("nab,dnb->dna", match.astype(history.dtype), history)


def make_mesh_walls(specs: Sequence[MeshSpec], position, radius, skin: float, friction: bool,
                    capacity_multiplier: float = 1.5, min_capacity: int = 4, rolling: bool | None = None) -> MeshWalls:
    """The state's mesh walls for particles at ``position`` (host side, concrete arrays).

    ``rolling``: allocate the rolling-moment history; default: when the specs were tagged by
    :func:`check_supported` for a scene with rolling resistance."""
    specs = list(specs)
    dim = int(np.shape(position)[1])
    for s in specs:
        if s.dim != dim:
            raise ParameterError(f"{s.name}: the mesh is {s.dim}D but the particles are {dim}D")
    if rolling is None:
        rolling = any(s.rolling for s in specs)
    verts, tris, tri_mesh, vert_mesh, body = [], [], [], [], []
    offset = 0
    for k, s in enumerate(specs):
        verts.append(s.vertices)
        body.append(s.vertices - s.centre)
        tris.append(s.triangles + offset)
        tri_mesh.append(np.full(len(s.triangles), k))
        vert_mesh.append(np.full(len(s.vertices), k))
        offset += len(s.vertices)
    vertices = jnp.asarray(np.concatenate(verts), dtype=float)
    triangles = jnp.asarray(np.concatenate(tris), dtype=jnp.int32)
    n, t = position.shape[0], triangles.shape[0]
    _, count = build_candidates(position, radius, vertices, triangles, skin, 1)
    need = int(np.max(np.asarray(count)))
    capacity = int(min(t, max(min_capacity, math.ceil(need * capacity_multiplier) + 1)))
    candidates, _ = build_candidates(position, radius, vertices, triangles, skin, capacity)
    k = len(specs)
    return MeshWalls(
        vertices=vertices,
        body_vertices=jnp.asarray(np.concatenate(body), dtype=float),
        triangles=triangles,
        triangle_mesh=jnp.asarray(np.concatenate(tri_mesh), dtype=jnp.int32),
        vertex_mesh=jnp.asarray(np.concatenate(vert_mesh), dtype=jnp.int32),
        centre=jnp.asarray(np.stack([s.centre for s in specs]), dtype=float),
        orientation=jnp.asarray(np.broadcast_to(np.eye(dim), (k, dim, dim)).copy(), dtype=float),
        velocity=jnp.asarray(np.stack([s.velocity for s in specs]), dtype=float),
        angular_velocity=jnp.asarray(np.stack([s.angular_velocity for s in specs]), dtype=float),
        candidates=candidates,
        history=jnp.zeros((dim, n, capacity)) if friction else None,
        reference_position=jnp.asarray(position),
        reference_vertices=vertices,
        reference_radius=jnp.asarray(np.broadcast_to(np.asarray(radius, float), (n,)), dtype=float),
        overflow=jnp.zeros((), bool),
        max_count=jnp.asarray(need, jnp.int32),
        rolling=jnp.zeros((3 if dim == 3 else 1, n, capacity)) if rolling else None,
        skin=float(skin),
    )


def check_initial_overlap(meshes: MeshWalls, position, radius, limit: float) -> None:
    gap = np.asarray(_triangle_distances(jnp.asarray(position), jnp.asarray(radius), meshes.vertices, meshes.triangles))
    ratio = -gap / np.asarray(radius)[:, None]
    if np.max(ratio) > limit:
        i, tri = np.unravel_index(np.argmax(ratio), ratio.shape)
        raise ParameterError(
            f"particle {i} overlaps mesh element {tri} by {-gap[i, tri]:.4g} ({ratio[i, tri]:.1%} of its radius); "
            f"allowed up to max_initial_overlap = {limit:.1%}")


def update_candidates(meshes: MeshWalls, position, radius) -> MeshWalls:
    """Rebuild the candidate list when particles plus mesh moved, plus the largest radius growth, exceed skin/2 since
    the last build (jittable).  The candidates are the elements within radius + skin, so a radius grown without a move
    (sample preparation's expansion) must count: a sphere grown into a mesh floor felt no force at all."""
    move_p = jnp.max(jnp.sum((position - meshes.reference_position) ** 2, axis=1))
    move_v = jnp.max(jnp.sum((meshes.vertices - meshes.reference_vertices) ** 2, axis=1))
    radius = _per_particle(meshes, radius)
    growth = jnp.max(radius - meshes.reference_radius, initial=0.0)  # shrinking needs no rebuild
    needs = jnp.sqrt(move_p) + jnp.sqrt(move_v) + growth > 0.5 * meshes.skin

    def rebuild(m):
        idx, count = build_candidates(position, radius, m.vertices, m.triangles, m.skin, m.capacity)
        history = None if m.history is None else remap_mesh_history(m.history, m.candidates, idx, m.n_triangles)
        rolling = None if m.rolling is None else remap_mesh_history(m.rolling, m.candidates, idx, m.n_triangles)
        count_max = jnp.max(count).astype(jnp.int32)
        return dataclasses.replace(m, candidates=idx, history=history, rolling=rolling, reference_position=position,
                                   reference_vertices=m.vertices, reference_radius=radius,
                                   overflow=m.overflow | (count_max > m.capacity),
                                   max_count=jnp.maximum(m.max_count, count_max))

    return jax.lax.cond(needs, rebuild, lambda m: m, meshes)


def _per_particle(meshes: MeshWalls, radius) -> jax.Array:
    """``radius`` (scalar or (N,)) as the (N,) radii of ``meshes.reference_radius``, in its dtype."""
    return jnp.broadcast_to(jnp.asarray(radius, meshes.reference_radius.dtype), meshes.reference_radius.shape)


def grown(meshes: MeshWalls, position, radius, factor: float = 1.5) -> MeshWalls:
    """Host side: a copy with a larger candidate list, rebuilt at ``position`` (history kept by triangle id)."""
    need = int(np.asarray(meshes.max_count))
    capacity = int(min(meshes.n_triangles, max(math.ceil(meshes.capacity * factor), need + 2)))
    idx, count = build_candidates(position, radius, meshes.vertices, meshes.triangles, meshes.skin, capacity)
    history = None if meshes.history is None else remap_mesh_history(meshes.history, meshes.candidates, idx, meshes.n_triangles)
    rolling = None if meshes.rolling is None else remap_mesh_history(meshes.rolling, meshes.candidates, idx, meshes.n_triangles)
    return dataclasses.replace(meshes, candidates=idx, history=history, rolling=rolling, reference_position=position,
                               reference_vertices=meshes.vertices, reference_radius=_per_particle(meshes, radius),
                               overflow=jnp.zeros((), bool),
                               max_count=jnp.maximum(jnp.max(count).astype(jnp.int32), 0))


def _rotation_matrix(rotation_vector):
    """Rodrigues: (K, 3) rotation vectors -> (K, 3, 3), smooth at zero angle."""
    theta2 = jnp.sum(rotation_vector**2, axis=-1)
    small = theta2 < 1e-12
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    sin_c = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    # (1 - cos t)/t^2 as 2 sin^2(t/2)/t^2: 1 - cos t cancels to 0 in float32 below t ~ 3e-4 (a step of I + skew)
    half_sinc = jnp.sin(0.5 * theta) / theta
    cos_c = jnp.where(small, 0.5 - theta2 / 24.0, 2.0 * half_sinc * half_sinc)
    x, y, z = rotation_vector[..., 0], rotation_vector[..., 1], rotation_vector[..., 2]
    zero = jnp.zeros_like(x)
    skew = jnp.stack([jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)], -2)
    eye = jnp.eye(3, dtype=rotation_vector.dtype)
    return eye + sin_c[..., None, None] * skew + cos_c[..., None, None] * (skew @ skew)


def _rotation_matrix_2d(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def advance(meshes: MeshWalls, dt) -> MeshWalls:
    """Move every mesh rigidly by one step of its prescribed velocity and angular velocity.

    A :class:`MeshHistory` in ``meshes.history`` (what ``mesh_contacts`` returns with rolling
    resistance) is split back into the shear and rolling histories."""
    if isinstance(meshes.history, MeshHistory):
        meshes = dataclasses.replace(meshes, history=meshes.history.shear, rolling=meshes.history.rolling)
    if meshes.dim == 2:
        orientation = _rotation_matrix_2d(meshes.angular_velocity * dt) @ meshes.orientation
    else:
        orientation = _rotation_matrix(meshes.angular_velocity * dt) @ meshes.orientation
    # One Newton-Schulz step back to the rotations, R (3 I - R^T R)/2: a product of float32 step rotations is not
    # orthogonal (cos t rounds to 1 for t < 3e-4: det 1 + t^2 per step), and a turning drum grew 0.8 % in 2e5 steps.
    gram = jnp.einsum("kji,kjl->kil", orientation, orientation)
    orientation = orientation @ (1.5 * jnp.eye(meshes.dim, dtype=orientation.dtype) - 0.5 * gram)
    centre = meshes.centre + meshes.velocity * dt
    rot = orientation[meshes.vertex_mesh]
    vertices = centre[meshes.vertex_mesh] + jnp.einsum("vij,vj->vi", rot, meshes.body_vertices)
    return dataclasses.replace(meshes, orientation=orientation, centre=centre, vertices=vertices)


# -- contacts -----------------------------------------------------------------------------

def _geometry(meshes: MeshWalls, position, radius):
    """Per slot (N, C): closest points, distances, regions, triangle vertex ids, active contacts."""
    t = meshes.n_triangles
    cand = meshes.candidates
    valid = cand < t
    tri_ids = meshes.triangles[jnp.minimum(cand, t - 1)]  # (N, C, 3)
    corners = meshes.vertices[tri_ids]  # (N, C, k, dim)
    x = position[:, None, :]
    q, region = _closest_point_on_element(x, corners)
    sep = q - x
    dist2 = _dot(sep, sep)
    r = radius[:, None]
    within = valid & (dist2 < r * r)
    # Features: the edge's or vertex's vertex ids (face: -1).
    fc = jnp.asarray(_FEATURE_CORNERS)[region]  # (N, C, 2); segments use regions FACE, VERTEX_A, VERTEX_B only
    feature = jnp.where(fc >= 0, jnp.take_along_axis(tri_ids, jnp.maximum(fc, 0), axis=2), -1)
    on_feature = region != FACE
    # contains[n, k, l]: triangle of slot l contains feature of slot k (both end vertices).
    has = (feature[:, :, None, :, None] == tri_ids[:, None, :, None, :]).any(-1)  # (N, C, C, 2)
    contains = has.all(-1)
    tol2 = (MERGE_TOLERANCE * r[:, :, None]) ** 2
    # ... or holds its point geometrically: at a T-junction (a vertex on another element's edge, common in CAD
    # exports), an unmerged seam or two meshes that abut, the edge point of one element lies on its neighbour
    # without sharing vertex ids, and was a second, tilted contact (+75 % on F_z beside a flat seam).  An element
    # l that holds q_k and has a closer point means q_k is not a local minimum of the distance (l is convex).
    # (a mask: no gradient flows through it, so none is traced)
    q_on_l, _ = _closest_point_on_element(jax.lax.stop_gradient(q)[:, :, None, :],
                                          jax.lax.stop_gradient(corners)[:, None, :, :, :])
    off = q_on_l - jax.lax.stop_gradient(q)[:, :, None, :]
    contains = contains | (_dot(off, off) < tol2)
    dq = q[:, :, None, :] - q[:, None, :, :]
    same_point = _dot(dq, dq) < tol2  # (N, C, C)
    # [k, l]: l closer than k.  d_k^2 - d_l^2 = (q_l - q_k) . (2 x - q_k - q_l), from the small difference of the
    # points: exact to rounding of that difference, where float32 d^2 ~ R^2 would lose lateral offsets below 1e-4 R.
    gain = _dot(q[:, None, :, :] - q[:, :, None, :], 2.0 * x[:, :, None, :] - q[:, :, None, :] - q[:, None, :, :])
    closer = gain > 0
    shadowed = on_feature & jnp.any(valid[:, None, :] & contains & closer & ~same_point, axis=2)
    candidate = within & ~shadowed
    c = cand.shape[1]
    earlier = jnp.tril(jnp.ones((c, c), bool), k=-1)  # [k, l]: l < k
    # Of coinciding points the closest is kept (a face point before the edge point 1e-4 R beside it), ties by slot.
    preferred = closer | ((gain == 0) & earlier[None])
    duplicate = jnp.any(candidate[:, None, :] & same_point & preferred, axis=2)
    active = candidate & ~duplicate
    return q, dist2, active, tri_ids, valid


def check_supported(specs, dim: int, rolling: bool) -> None:
    """Check the meshes against the scene (called by ``dem.init``): every mesh has the particles' dimension
    (triangle meshes in 3D, polylines in 2D).  With rolling resistance the specs in the list are tagged
    (``MeshSpec.rolling``) so that :func:`make_mesh_walls` allocates the rolling-moment history."""
    for k, s in enumerate(specs):
        if s.dim != dim:
            kind = "triangle meshes (mesh_wall, load_mesh, box_mesh, grid_mesh)" if dim == 3 else \
                "polylines (polyline_wall, segment_wall, rectangle_polyline)"
            raise ParameterError(f"meshes[{k}] ({s.name}) is a {s.dim}D mesh but the particles are dim = {dim}: "
                                 f"use {kind}")
        if bool(s.rolling) != bool(rolling):
            specs[k] = dataclasses.replace(s, rolling=bool(rolling))


def _wall_spin(meshes: MeshWalls, k):
    """Angular velocity of the mesh of every slot: (3, N, C) in 3D, (N, C) in 2D."""
    if meshes.dim == 2:
        return meshes.angular_velocity[k]
    return jnp.moveaxis(meshes.angular_velocity[k], -1, 0)


def mesh_contacts(state, params, history=None, details: bool = False, rolling=None):
    """Forces and moments on every particle from the mesh walls.

    Returns ``(force (dim, N), torque (3, N) | (N,) | None, new_history)``; with
    ``details`` also a dict of per-slot (N, C) quantities: ``active`` mask,
    contact ``point`` and unit ``normal`` (N, C, dim), ``normal_force_magnitude``,
    ``normal_force`` and ``tangential_force`` vectors (dim, N, C), and with rolling
    resistance the ``rolling_moment`` (3 | 1, N, C).

    With rolling resistance (``rolling`` the :class:`RollingResistance` parameters and
    ``state.meshes.rolling`` allocated) ``new_history`` is a :class:`MeshHistory` of the
    new shear and rolling histories, which :func:`advance` unpacks.
    """
    from particlejax.dem.contact import contact_response_c
    from particlejax.dem.step import _columns, _current_spin, _current_velocity, _rolling_moment, _sum_over_partners

    config = state.config
    meshes = state.meshes
    dim = config.dim
    use_rolling = rolling is not None and meshes.rolling is not None
    if rolling is not None and config.rolling and meshes.rolling is None:
        raise ParameterError("the scene has rolling resistance but its meshes keep no rolling history: build the state "
                         "with dem.init(..., meshes=...) and DEMParams(rolling=...) (make_mesh_walls(rolling=True))")
    position = state.position
    q, dist2, active, tri_ids, valid = _geometry(meshes, position, state.radius)
    r = state.radius[:, None]
    dist = jnp.sqrt(jnp.where(active, dist2, 1.0))
    sep = q - position[:, None, :]
    normal_s = jnp.where(active[..., None], sep / dist[..., None], 0.0)  # (N, C, dim) from the particle to the wall
    normal = tuple(normal_s[..., i] for i in range(dim))
    overlap = jnp.where(active, r - dist, 0.0)
    lever = r - 0.5 * overlap
    vel = tuple(c[:, None] for c in _columns(_current_velocity(state)))
    spin = None
    if config.rotation:
        from particlejax.dem.contact import cadd, cscale, cspin_velocity

        spin = _current_spin(state)
        w = tuple(c[:, None] for c in _columns(spin)) if dim == 3 else spin[:, None]
        vel = cadd(vel, cspin_velocity(w, cscale(lever, normal)))
    # Wall velocity at the contact point: v + omega x (q - centre) of the element's mesh.
    tri = jnp.minimum(meshes.candidates, meshes.n_triangles - 1)
    k = meshes.triangle_mesh[tri]  # (N, C)
    arm = q - meshes.centre[k]
    if dim == 3:
        wall_vel = meshes.velocity[k] + jnp.cross(meshes.angular_velocity[k], arm)
    else:
        omega_k = meshes.angular_velocity[k][..., None]
        wall_vel = meshes.velocity[k] + omega_k * jnp.stack([-arm[..., 1], arm[..., 0]], -1)
    relative_velocity = tuple(wall_vel[..., i] - vel[i] for i in range(dim))
    effective_mass = jnp.broadcast_to(state.mass[:, None], active.shape)
    reduced_radius = jnp.broadcast_to(r, active.shape)
    roll_history = meshes.rolling if use_rolling else None
    shear_c = None
    if history is not None or roll_history is not None:
        history, roll_history = _inherit([history, roll_history], active, tri_ids, valid)
    if history is not None:
        shear_c = tuple(history[i] for i in range(dim))
    f_n, f_normal, f_tangent, new_history = contact_response_c(
        params, config.damping, normal, overlap, active, relative_velocity, effective_mass, reduced_radius, shear_c,
        state.dt,
    )
    force, torque, new_history = _sum_over_partners(config, state.n_particles, normal, lever, f_normal, f_tangent,
                                                    new_history)
    m_roll = None
    if use_rolling:
        # rrlinear as on the plane walls (step.wall_contacts), with the wall's own spin: omega_wall - omega_particle.
        particle_spin = spin.T[:, :, None] if dim == 3 else spin[None, :, None]
        wall_spin = _wall_spin(meshes, k)
        relative_spin = (wall_spin if dim == 3 else wall_spin[None]) - particle_spin
        m_roll = _rolling_moment(rolling, params, jnp.stack(normal), jnp.stack(f_normal), overlap, active,
                                 relative_spin, reduced_radius, roll_history, state.dt)
        torque = torque + (jnp.sum(m_roll, axis=-1) if dim == 3 else jnp.sum(m_roll[0], axis=-1))
        new_history = MeshHistory(new_history, m_roll)
    if not details:
        return force, torque, new_history
    info = dict(active=active, point=q, normal=normal_s, normal_force_magnitude=f_n,
                normal_force=jnp.stack(f_normal),
                tangential_force=None if f_tangent is None else jnp.stack(f_tangent), rolling_moment=m_roll)
    return force, torque, new_history, info


def _inherit(histories, active, tri_ids, valid):
    """Histories of contacts that just ended pass to new contacts on elements sharing a vertex (rolling over an
    edge or a polyline vertex), split evenly between the receivers.  ``histories``: arrays (d, N, C) or None."""
    present = [h for h in histories if h is not None]
    had = jnp.zeros(active.shape, bool)
    for h in present:
        had = had | jnp.any(h != 0, axis=0)  # (N, C): active last step (inactive slots are zeroed)
    donor = had & ~active
    receiver = active & ~had
    share = (tri_ids[:, :, None, :, None] == tri_ids[:, None, :, None, :]).any((-1, -2))  # (N, C, C)
    share = share & valid[:, :, None] & valid[:, None, :]
    link = share & receiver[:, :, None] & donor[:, None, :]  # [k, l]: l gives to k
    receivers_per_donor = jnp.sum(link, axis=1)  # (N, C) over k
    weight = link / jnp.maximum(receivers_per_donor, 1)[:, None, :]
    out = []
    for h in histories:
        if h is None:
            out.append(None)
        else:
            out.append(h + jnp.einsum("nkl,dnl->dnk", weight.astype(h.dtype), h))
    return out


@jax.jit  # eagerly, the geometry pass compiles ~100 small programs on the first call
def active_contact_count(state) -> jax.Array:
    """(N,) number of active mesh contacts per particle (after the no-double-contact rule)."""
    _, _, active, _, _ = _geometry(state.meshes, state.position, state.radius)
    return jnp.sum(active, axis=1)


def mesh_overlap(state) -> jax.Array:
    """Overlap of each mesh candidate slot (N, C), 0 where the slot is no contact (aligned with the shear history)."""
    q, dist2, active, _, _ = _geometry(state.meshes, state.position, state.radius)
    r = state.radius[:, None]
    return jnp.where(active, r - jnp.sqrt(jnp.where(active, dist2, 1.0)), 0.0)


def mesh_elastic_energy(state, params) -> jax.Array:
    """Normal spring energy stored in the mesh contacts."""
    from particlejax.dem.step import _normal_energy

    overlap = mesh_overlap(state)
    return jnp.sum(_normal_energy(params, overlap, jnp.broadcast_to(state.radius[:, None], overlap.shape)))
