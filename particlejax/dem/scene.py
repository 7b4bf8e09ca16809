"""TOML scene files for DEM runs (``particlejax run SCENE.toml``).

A scene file is *data*: it is parsed with :mod:`tomllib`, every key is checked
against the schema below (an unknown key is an error, so typos are not
swallowed), every value is type- and range-checked, and no code is evaluated.
Errors are :class:`SceneError` (a :class:`~particlejax.core.ParameterError`)
naming the key path, e.g. ``contact.friction``.

Format (all lengths, times and masses in one consistent unit system)::

    [scene]
    dimension = 3            # 2 (discs) or 3 (spheres)
    dt = 1e-4                # or dt_fraction = 0.2 (of the critical time step, in (0, 0.5])
    steps = 20000            # at most 2^31 - 1 (the int32 step counter)
    save_every = 1000        # divides steps (default: its largest divisor <= steps/20, about 20 frames)
    gravity = [0, 0, -9.81]
    periodic = false         # periodic box = [domain] upper - lower
    damping_form = "ratio"   # "ratio" (beta) or "per_unit_mass" (LAMMPS gamma)
    skin = 0.2               # neighbour skin (default: 0.2 mean diameter)
    local_damping = false    # PFC local damping (true: contact.local_damping is applied)

    [domain]                 # box walls on every face (open_top, with walls, leaves the +z/+y face open)
    lower = [0, 0, 0]
    upper = [10, 10, 20]
    walls = true
    open_top = true

    [[walls]]                # extra plane walls
    point = [0, 0, 0]
    normal = [0, 0, 1]
    velocity = [0, 0, 0]     # optional

    [[meshes]]               # triangle-mesh walls (3D), read with trimesh: STL, OBJ, PLY...
    file = "hopper.stl"      # relative to the working directory
    scale = 0.001            # optional: vertex coordinates times scale, then + translate
    translate = [0, 0, 0]    # optional
    velocity = [0, 0, 0]     # optional: prescribed rigid motion
    angular_velocity = [0, 0, 0]   # optional, about centre (default: the vertex mean)
    centre = [0, 0, 0]       # optional

    [particles]              # a key of another generator (e.g. counts with "list") is an error
    generator = "lattice"    # "lattice", "random" or "list"
    counts = [8, 8, 8]       # lattice: sites per axis
    spacing = 1.2            # lattice spacing
    origin = [1, 1, 1]       # lattice: first site (optional)
    jitter = 0.05            # lattice: random lateral jitter (optional)
    n = 500                  # random: number of particles (placed in the domain)
    positions = [[0,0,0], [1,0,0]]   # list
    radius = 0.5             # or a table, see [particles.radius]
    density = 2500.0
    velocity = [0, 0, 0]     # initial velocity of every particle (optional)
    seed = 0                 # >= 0: the radii; the positions use an independent stream derived from it

    [particles.radius]       # a size distribution instead of a fixed radius
    distribution = "uniform" # "uniform" (r_min, r_max), "lognormal" (median, sigma[, r_min, r_max]),
                             # "sieve" (sizes = diameters, passing = cumulative mass fractions)

    [contact]
    model = "linear"         # "linear" (normal_stiffness, shear_stiffness) or "hertz" (shear_modulus, poisson_ratio)
    normal_stiffness = 1e5
    shear_stiffness = 3e4    # default 0: then friction > 0 is refused (no tangential force) unless shear_damping > 0
    normal_damping = 0.2
    shear_damping = 0.0
    friction = 0.5
    local_damping = 0.0      # alpha in [0, 1); > 0 needs scene.local_damping = true

    [output]                 # file names in the output directory (no directories)
    h5md = "scene.h5"        # .h5, .h5md or .hdf5 (the XDMF sidecar gets .xdmf)
    png = "scene.png"        # any image format matplotlib writes: .png, .pdf, .svg, ...

Every check is made when the scene is loaded (and again by :func:`run_scene` before it opens the
trajectory file), so a refused scene never truncates an earlier run's output.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError
from particlejax.core.runner import MAX_STEPS
from particlejax.core.validation import check_out_dir, is_plain_file_name


def _default_save_every(steps: int) -> int:
    """The largest divisor of ``steps`` that is at most ``steps // 20`` (about 20 frames; 1 for < 40 steps)."""
    target = max(1, steps // 20)
    divisors = {d for k in range(1, math.isqrt(steps) + 1) if steps % k == 0 for d in (k, steps // k)}
    return max(d for d in divisors if d <= target)


class SceneError(ParameterError):
    """A scene file is malformed or a value is out of range; the message names the key."""


_SCHEMA: dict[str, dict[str, tuple]] = {
    "scene": {
        "dimension": (int,), "dt": (float,), "dt_fraction": (float,), "steps": (int,), "save_every": (int,),
        "gravity": (list,), "periodic": (bool,), "damping_form": (str,), "skin": (float,), "title": (str,),
        "local_damping": (bool,),
    },
    "domain": {"lower": (list,), "upper": (list,), "walls": (bool,), "open_top": (bool,)},
    "particles": {
        "generator": (str,), "counts": (list,), "spacing": (float,), "origin": (list,), "jitter": (float,),
        "n": (int,), "positions": (list,), "radius": (float, dict), "density": (float,), "velocity": (list,),
        "seed": (int,),
    },
    "contact": {
        "model": (str,), "normal_stiffness": (float,), "shear_stiffness": (float,), "shear_modulus": (float,),
        "poisson_ratio": (float,), "normal_damping": (float,), "shear_damping": (float,), "friction": (float,),
        "local_damping": (float,),
    },
    "output": {"h5md": (str,), "png": (str,)},
}
_WALL_KEYS = {"point": (list,), "normal": (list,), "velocity": (list,)}
_MESH_KEYS = {"file": (str,), "scale": (float,), "translate": (list,), "velocity": (list,), "angular_velocity": (list,),
              "centre": (list,)}
_RADIUS_KEYS = {
    "distribution": (str,), "r_min": (float,), "r_max": (float,), "median": (float,), "sigma": (float,),
    "sizes": (list,), "passing": (list,),
}
_REQUIRED = {"scene": ("dimension", "steps"), "particles": ("generator", "radius"), "contact": ("model",)}


@dataclasses.dataclass
class Scene:
    """A checked scene: everything needed to build the state and run it."""

    state: Any
    params: Any
    steps: int
    save_every: int
    h5md: str
    png: str
    title: str
    description: dict


def _typed(path: str, value: Any, kinds: tuple) -> Any:
    if float in kinds and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        names = " or ".join("number" if k is float else k.__name__ for k in kinds)
        raise SceneError(f"{path} must be a {names}; got {type(value).__name__} {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise SceneError(f"{path} must be finite; got {value!r}")
    return value


def _check_table(path: str, table: Any, schema: dict) -> dict:
    if not isinstance(table, dict):
        raise SceneError(f"[{path}] must be a table; got {type(table).__name__}")
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise SceneError(f"unknown key {path}.{unknown[0]} (allowed: {', '.join(sorted(schema))})")
    return {k: _typed(f"{path}.{k}", v, schema[k]) for k, v in table.items()}


def _numbers_only(value: Any) -> bool:
    """True when ``value`` is a number or (nested) lists of numbers; TOML strings and booleans are not
    (np.asarray(..., float) read "-9.81" as -9.81 and true as 1.0)."""
    if isinstance(value, (list, tuple)):
        return all(_numbers_only(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _vector(path: str, value: Any, dim: int | None = None) -> np.ndarray:
    if not _numbers_only(value):
        raise SceneError(f"{path} must be a list of numbers; got {value!r}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SceneError(f"{path} must be a list of numbers; got {value!r}") from None
    if arr.ndim != 1 or (dim is not None and arr.size != dim):
        raise SceneError(f"{path} must be a list of {dim if dim else 'some'} numbers; got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise SceneError(f"{path} must be finite; got {value!r}")
    return arr


def _positive(path: str, value: float) -> float:
    if not value > 0:
        raise SceneError(f"{path} must be in (0, inf); got {value!r}")
    return value


def load_scene(path: str | Path) -> Scene:
    """Parse and check a scene file."""
    try:
        text = Path(path).read_bytes().decode("utf-8")  # TOML is UTF-8 (read_text used the locale's encoding)
    except OSError as exc:
        raise SceneError(f"cannot read scene file {path}: {exc.strerror}") from None
    except UnicodeDecodeError:  # an .h5 passed by mistake raised a raw traceback
        raise SceneError(f"scene file {path} is not UTF-8 text (a TOML scene file)") from None
    return load_scene_text(text)


def load_scene_text(text: str) -> Scene:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"scene file is not valid TOML: {exc}") from None
    return scene_from_dict(data)


def scene_from_dict(data: dict) -> Scene:
    """Check a parsed scene and build the DEM state and parameters."""
    from particlejax import dem
    from particlejax.dem import generate
    from particlejax.dem.init import HERTZ_DT_FRACTION, LINEAR_DT_FRACTION

    if not isinstance(data, dict):
        raise SceneError("a scene must be a table")
    unknown = sorted(set(data) - set(_SCHEMA) - {"walls", "meshes"})
    if unknown:
        raise SceneError(f"unknown table [{unknown[0]}] (allowed: {', '.join(sorted(_SCHEMA))}, walls, meshes)")
    tables = {name: _check_table(name, data.get(name, {}), schema) for name, schema in _SCHEMA.items()}
    for name, keys in _REQUIRED.items():
        for key in keys:
            if key not in tables[name]:
                raise SceneError(f"missing required key {name}.{key}")
    scene, domain, particles, contact, output = (tables[k] for k in ("scene", "domain", "particles", "contact", "output"))

    dim = scene["dimension"]
    if dim not in (2, 3):
        raise SceneError(f"scene.dimension must be 2 or 3; got {dim}")
    steps = scene["steps"]
    if not 1 <= steps <= MAX_STEPS:  # the step counter is int32: 2^31 steps crashed after the output was opened
        raise SceneError(f"scene.steps must be in [1, {MAX_STEPS}] (2^31 - 1, the int32 step counter); got {steps}")
    # default: about 20 frames, at a divisor of steps (steps // 20 need not divide it: 45 steps gave save_every = 2)
    save_every = scene.get("save_every", _default_save_every(steps))
    if save_every < 1 or steps % save_every:
        raise SceneError(f"scene.save_every must be >= 1 and divide scene.steps ({steps}); got {save_every}")
    gravity = _vector("scene.gravity", scene.get("gravity", [0.0] * dim), dim)
    damping_form = scene.get("damping_form", "ratio")
    if damping_form not in ("ratio", "per_unit_mass"):
        raise SceneError(f"scene.damping_form must be 'ratio' or 'per_unit_mass'; got {damping_form!r}")
    if ("dt" in scene) == ("dt_fraction" in scene):
        raise SceneError("give exactly one of scene.dt and scene.dt_fraction")

    # contact law
    model = contact.pop("model")
    common = {k: contact[k] for k in ("normal_damping", "shear_damping", "friction", "local_damping") if k in contact}
    try:
        if model == "linear":
            if "normal_stiffness" not in contact:
                raise SceneError("missing required key contact.normal_stiffness (model = 'linear')")
            for k in ("shear_modulus", "poisson_ratio"):
                if k in contact:
                    raise SceneError(f"contact.{k} belongs to model = 'hertz', not 'linear'")
            if contact.get("friction", 0.0) > 0 and contact.get("shear_stiffness", 0.0) == 0 \
                    and contact.get("shear_damping", 0.0) == 0:
                # k_s = 0 (the default) and no shear dashpot: no tangential force, a sphere slid on at friction 0.5
                raise SceneError(f"contact.friction = {contact['friction']} needs contact.shear_stiffness > 0 "
                                 f"(model = 'linear': without it there is no tangential force to cap)")
            params = dem.LinearContact.create(normal_stiffness=contact["normal_stiffness"],
                                              shear_stiffness=contact.get("shear_stiffness", 0.0),
                                              gravity=gravity, damping=damping_form, **common)
        elif model == "hertz":
            for k in ("shear_modulus", "poisson_ratio"):
                if k not in contact:
                    raise SceneError(f"missing required key contact.{k} (model = 'hertz')")
            for k in ("normal_stiffness", "shear_stiffness"):
                if k in contact:
                    raise SceneError(f"contact.{k} belongs to model = 'linear', not 'hertz'")
            params = dem.HertzMindlin.create(shear_modulus=contact["shear_modulus"], poisson_ratio=contact["poisson_ratio"],
                                             gravity=gravity, damping=damping_form, **common)
        else:
            raise SceneError(f"contact.model must be 'linear' or 'hertz'; got {model!r}")
    except SceneError:
        raise
    except ParameterError as exc:
        raise SceneError(f"contact: {exc}") from None
    if contact.get("local_damping", 0.0) > 0 and not scene.get("local_damping", False):
        raise SceneError(f"contact.local_damping = {contact['local_damping']:g} needs scene.local_damping = true "
                         "(without it the state has no local damping and the coefficient would be ignored)")

    # domain and walls
    lower = upper = None
    if domain:
        if "lower" not in domain or "upper" not in domain:
            raise SceneError("[domain] needs both lower and upper")
        lower = _vector("domain.lower", domain["lower"], dim)
        upper = _vector("domain.upper", domain["upper"], dim)
        if np.any(upper <= lower):
            raise SceneError(f"domain.upper must exceed domain.lower on every axis; got {upper} <= {lower}")
    periodic = scene.get("periodic", False)
    if periodic and lower is None:
        raise SceneError("scene.periodic = true needs a [domain] (the periodic box)")
    if domain.get("open_top") and not domain.get("walls", not periodic):  # no box walls: open_top would be ignored
        raise SceneError("domain.open_top needs domain.walls = true (the box walls; "
                         f"{'scene.periodic = true has none' if periodic else 'domain.walls = false'})")
    wall_points, wall_normals, wall_velocities = [], [], []
    if domain.get("walls", not periodic) and lower is not None:
        if periodic:
            raise SceneError("domain.walls = true contradicts scene.periodic = true")
        box = dem.box_walls(lower, upper, open_top=domain.get("open_top", False))
        wall_points += list(np.asarray(box.point))
        wall_normals += list(np.asarray(box.normal))
        wall_velocities += [np.zeros(dim)] * box.count
    raw_walls = data.get("walls", [])
    if not isinstance(raw_walls, list):
        raise SceneError("walls must be an array of tables ([[walls]])")
    for k, wall in enumerate(raw_walls):
        wall = _check_table(f"walls[{k}]", wall, _WALL_KEYS)
        for key in ("point", "normal"):
            if key not in wall:
                raise SceneError(f"missing required key walls[{k}].{key}")
        normal = _vector(f"walls[{k}].normal", wall["normal"], dim)
        if not np.linalg.norm(normal) > 0:
            raise SceneError(f"walls[{k}].normal must be a non-zero vector")
        wall_points.append(_vector(f"walls[{k}].point", wall["point"], dim))
        wall_normals.append(normal)
        wall_velocities.append(_vector(f"walls[{k}].velocity", wall.get("velocity", [0.0] * dim), dim))
    walls = dem.make_walls(np.array(wall_points), np.array(wall_normals), np.array(wall_velocities)) if wall_points else None
    if "meshes" in data and dim != 3:  # 2D walls are polylines, which a scene file has no key for
        raise SceneError(f"[[meshes]] needs scene.dimension = 3 (triangle meshes); got {dim}")
    meshes = _meshes(data.get("meshes", []))

    # particles
    seed = particles.get("seed", 0)
    if seed < 0:
        raise SceneError(f"particles.seed must be an integer >= 0; got {seed}")
    generator = particles["generator"]
    radius_spec = particles["radius"]
    try:
        try:
            position, radius = _particles(particles, generator, radius_spec, dim, seed, lower, upper, periodic, generate)
        except SceneError:
            raise
        except ParameterError as exc:  # a generator's own check names its argument ("jitter"), not the scene key
            raise SceneError(f"particles: {exc}") from None
        density = _positive("particles.density", particles.get("density", 1.0))
        velocity = None
        if "velocity" in particles:
            velocity = np.broadcast_to(_vector("particles.velocity", particles["velocity"], dim), position.shape).copy()
        skin = scene.get("skin")
        if skin is not None and skin < 0:
            raise SceneError(f"scene.skin must be in [0, inf); got {skin}")
        dt = scene.get("dt", 1.0)
        if "dt" in scene:
            _positive("scene.dt", dt)
        state = dem.init(position, radius, params, dt=dt, density=density, velocity=velocity, walls=walls, meshes=meshes,
                         box=None if lower is None else upper - lower, origin=lower, periodic=periodic,
                         damping=damping_form, skin=skin, local_damping=scene.get("local_damping", False),
                         allow_unstable_dt="dt_fraction" in scene)
        if "dt_fraction" in scene:
            fraction = scene["dt_fraction"]
            # the same bound as an explicit dt (dem.check_time_step); (0, 1) was stated, then 0.7 refused as a dt
            limit = HERTZ_DT_FRACTION if state.config.contact == "hertz" else LINEAR_DT_FRACTION
            if not 0 < fraction <= limit:
                raise SceneError(f"scene.dt_fraction must be in (0, {limit}] (a fraction of the critical time step); "
                                 f"got {fraction}")
            dt = fraction * float(dem.critical_time_step(state, params))
            state = dataclasses.replace(state, dt=jnp.asarray(dt, dtype=state.dt.dtype), allow_unstable_dt=False)
            # the same refusals as an explicit dt (e.g. above 0.5 of critical for linear contacts)
            dem.check_time_step(state, params)
        state.check_params(params)  # what the runner checks first, so that a loaded scene runs
    except SceneError:
        raise
    except ParameterError as exc:
        # dem.init's time-step refusals offer allow_unstable_dt=True, which a scene file has no key for
        raise SceneError(str(exc).replace("reduce dt, or pass allow_unstable_dt=True to override",
                                          "reduce scene.dt, or give scene.dt_fraction of the critical step")) from None

    h5md, png = _output_names(output.get("h5md", "scene.h5"), output.get("png", "scene.png"))
    description = {k: v for k, v in data.items()}
    return Scene(state, params, steps, save_every, h5md, png, scene.get("title", "particlejax DEM scene"), description)


_H5MD_SUFFIXES = (".h5", ".h5md", ".hdf5")


def _output_names(h5md: str, png: str) -> tuple[str, str]:
    """[output] h5md and png, checked (see :func:`_output_name`)."""
    from matplotlib.backend_bases import FigureCanvasBase

    images = tuple(f".{ext}" for ext in FigureCanvasBase.get_supported_filetypes())
    return (_output_name("output.h5md", h5md, _H5MD_SUFFIXES, ".h5, .h5md or .hdf5"),
            _output_name("output.png", png, images, f"an image format matplotlib writes ({', '.join(images)})"))


def _output_name(path: str, name: str, suffixes: tuple[str, ...], allowed: str) -> str:
    """A file name in the output directory with a suffix from ``suffixes``: checked before the run, because a
    bad name failed only after it (matplotlib, h5py), and h5md = png overwrote the trajectory with the picture
    (the two suffix sets are disjoint, and neither holds the trajectory's .xdmf sidecar)."""
    if not is_plain_file_name(name):
        raise SceneError(f"{path} must be a file name ending in {allowed}, written into the output directory "
                         f"(no directories); got {name!r}")
    if Path(name).suffix.lower() not in suffixes or not Path(name).stem:
        raise SceneError(f"{path} must be a file name ending in {allowed}; got {name!r}")
    return name


def _meshes(raw) -> list:
    """[[meshes]] tables -> MeshSpec list (files read with trimesh through dem.mesh.load_mesh)."""
    from particlejax.dem.mesh import load_mesh

    if not isinstance(raw, list):
        raise SceneError("meshes must be an array of tables ([[meshes]])")
    specs = []
    for k, table in enumerate(raw):
        table = _check_table(f"meshes[{k}]", table, _MESH_KEYS)
        if "file" not in table:
            raise SceneError(f"missing required key meshes[{k}].file")
        vectors = {key: _vector(f"meshes[{k}].{key}", table[key], 3) for key in ("translate", "velocity", "angular_velocity", "centre")
                   if key in table}
        scale = _positive(f"meshes[{k}].scale", table.get("scale", 1.0))
        if not Path(table["file"]).is_file():
            raise SceneError(f"meshes[{k}].file: no such file {table['file']!r}")
        try:
            specs.append(load_mesh(table["file"], scale=scale, **vectors))
        except ParameterError as exc:
            raise SceneError(f"meshes[{k}]: {exc}") from None
    return specs


# keys that only one generator / distribution reads: given to another they were silently ignored
_GENERATOR_KEYS = {"counts": "lattice", "spacing": "lattice", "origin": "lattice", "jitter": "lattice", "n": "random",
                   "positions": "list"}
_DISTRIBUTION_KEYS = {"uniform": ("r_min", "r_max"), "lognormal": ("median", "sigma", "r_min", "r_max"),
                      "sieve": ("sizes", "passing")}


def _particles(particles, generator, radius_spec, dim, seed, lower, upper, periodic, generate):
    if generator in ("lattice", "random", "list"):
        for key, owner in _GENERATOR_KEYS.items():
            if key in particles and owner != generator:
                raise SceneError(f"particles.{key} belongs to generator = '{owner}', not '{generator}'")
    if generator == "lattice":
        for key in ("counts", "spacing"):
            if key not in particles:
                raise SceneError(f"missing required key particles.{key} (generator = 'lattice')")
        counts = _vector("particles.counts", particles["counts"], dim)
        if np.any(counts < 1) or np.any(counts != np.round(counts)):
            raise SceneError(f"particles.counts must be whole numbers >= 1; got {particles['counts']}")
        if np.prod(counts) > 2_000_000:
            raise SceneError(f"particles.counts asks for {int(np.prod(counts))} particles; at most 2,000,000")
        spacing = _positive("particles.spacing", particles["spacing"])
        origin = _vector("particles.origin", particles["origin"], dim) if "origin" in particles else None
        position = generate.cubic_lattice(counts.astype(int), spacing, origin, particles.get("jitter", 0.0),
                                          list(range(dim - 1)), _position_seed(seed))
    elif generator == "random":
        if "n" not in particles:
            raise SceneError("missing required key particles.n (generator = 'random')")
        if lower is None:
            raise SceneError("generator = 'random' needs a [domain] to place the particles in")
        if not 1 <= particles["n"] <= 200_000:
            raise SceneError(f"particles.n must be in [1, 200000]; got {particles['n']}")
        position = None
    elif generator == "list":
        if "positions" not in particles:
            raise SceneError("missing required key particles.positions (generator = 'list')")
        try:
            if not _numbers_only(particles["positions"]):
                raise TypeError
            position = np.asarray(particles["positions"], dtype=float)
        except (TypeError, ValueError):
            raise SceneError("particles.positions must be a list of [x, y(, z)] number lists") from None
        if position.ndim != 2 or position.shape[1] != dim or not np.all(np.isfinite(position)):
            raise SceneError(f"particles.positions must be a list of finite {dim}-vectors")
    else:
        raise SceneError(f"particles.generator must be 'lattice', 'random' or 'list'; got {generator!r}")
    n = particles["n"] if generator == "random" else len(position)
    radius = _radii(radius_spec, n, seed, generate)
    if generator == "random":
        position = generate.random_packing(radius, lower, upper, seed=_position_seed(seed), periodic=periodic)
    return position, radius


def _position_seed(seed: int) -> int:
    """A stream for the positions independent of the radii's (which use ``seed`` itself).

    With one seed for both, the 2D lattice's x-jitter and the radii were the same uniform numbers:
    every disc's shift was a linear function of its size (correlation 1.0)."""
    return int(np.random.SeedSequence([int(seed), 1]).generate_state(1)[0])


def _radii(spec, n, seed, generate):
    if isinstance(spec, float):
        return np.full(n, _positive("particles.radius", spec))
    spec = _check_table("particles.radius", spec, _RADIUS_KEYS)
    kind = spec.get("distribution")
    need = {"uniform": ("r_min", "r_max"), "lognormal": ("median", "sigma"), "sieve": ("sizes", "passing")}
    if kind not in need:
        raise SceneError(f"particles.radius.distribution must be 'uniform', 'lognormal' or 'sieve'; got {kind!r}")
    for key in need[kind]:
        if key not in spec:
            raise SceneError(f"missing required key particles.radius.{key} (distribution = '{kind}')")
    for key in spec:
        if key != "distribution" and key not in _DISTRIBUTION_KEYS[kind]:
            owner = next(k for k, keys in _DISTRIBUTION_KEYS.items() if key in keys)
            raise SceneError(f"particles.radius.{key} belongs to distribution = '{owner}', not '{kind}'")
    for key in ("r_min", "r_max", "median"):
        if key in spec:
            _positive(f"particles.radius.{key}", spec[key])
    if kind == "uniform":
        return generate.radii_uniform(n, spec["r_min"], spec["r_max"], seed)
    if kind == "lognormal":
        return generate.radii_lognormal(n, spec["median"], spec["sigma"], spec.get("r_min"), spec.get("r_max"), seed)
    return generate.radii_from_sieve(n, _vector("particles.radius.sizes", spec["sizes"]),
                                     _vector("particles.radius.passing", spec["passing"]), seed)


DEFAULT_SCENE = """\
# particlejax demo: spheres poured from a jittered lattice into a box, settling under gravity.
[scene]
title = "spheres settling in a box"
dimension = 3
dt_fraction = 0.1
steps = 10000
save_every = 500
gravity = [0.0, 0.0, -9.81]

[domain]
lower = [0.0, 0.0, 0.0]
upper = [0.12, 0.12, 0.4]
walls = true
open_top = true

[particles]
generator = "lattice"
counts = [5, 5, 14]
spacing = 0.022
origin = [0.016, 0.016, 0.012]
jitter = 0.002
density = 2500.0
seed = 1

[particles.radius]
distribution = "uniform"
r_min = 0.006
r_max = 0.008

[contact]
model = "linear"
normal_stiffness = 2.0e4
shear_stiffness = 6.0e3
normal_damping = 0.3
shear_damping = 0.1
friction = 0.5

[output]
h5md = "demo.h5"
png = "demo.png"
"""


def run_scene(scene: Scene, out_dir: str | Path, progress: bool | None = None) -> dict:
    """Run a checked scene, writing the H5MD trajectory and a PNG picture into ``out_dir``."""
    from particlejax.core.io import H5MDWriter
    from particlejax.core.plotting import particles_png
    from particlejax.core.runner import check_run, run
    from particlejax.dem import step

    state = scene.state
    # every check the runner makes, before the writer is opened: H5MDWriter truncates an earlier trajectory
    check_run(state, scene.params, scene.steps, save_every=scene.save_every)
    h5md, png = _output_names(scene.h5md, scene.png)
    check_out_dir(out_dir)  # an existing file raised FileExistsError from mkdir
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    h5_path = out / h5md
    png_path = out / png
    attrs = {"scene": scene.description, "dt": float(state.dt), "contact": state.config.contact}
    with H5MDWriter(h5_path, dimension=state.config.dim, box_edges=np.asarray(state.config.box),
                    periodic=(state.config.periodic,) * state.config.dim, attrs=attrs) as writer:
        result = run(step, state, scene.params, scene.steps, save_every=scene.save_every, output=writer, progress=progress)
    final = result.state
    particles_png(png_path, final.position, final.radius, final.velocity, title=f"{scene.title}, t = {float(final.time):.3g}")
    z = np.asarray(final.position)[:, -1]
    return {
        "h5md": str(h5_path),
        "png": str(png_path),
        "particles": final.n_particles,
        "steps": scene.steps,
        "time": float(final.time),
        "mean_height": float(z.mean()),
        "max_speed": float(np.linalg.norm(np.asarray(final.velocity), axis=1).max()),
        "wall_time": result.wall_time,
    }
