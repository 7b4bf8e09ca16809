"""Parameter sweeps: grid, Latin hypercube or Sobol designs evaluated with ``jax.vmap`` in chunks.

``sweep(fn, space, design="sobol", n=64, chunk_size=32)`` evaluates
``fn(values) -> {name: array}`` (or a single array) at every design point;
``sweep_model(model, space, ...)`` sweeps a calibration scene with its checks
and units (what ``particlejax sweep CONFIG.toml`` runs).
Points are processed in chunks of ``chunk_size`` (one compiled program, the
last chunk is padded), so memory is bounded by one chunk.

Scale-out: the batch axis of each chunk is sharded over ``devices`` (default:
all of ``jax.devices()``) with a ``NamedSharding`` over a 1-D ``Mesh`` named
``"batch"``; XLA runs each device's slice of the vmapped program on that device.
With several processes (``jax.distributed.initialize(...)`` before the call,
one process per host or per GPU) ``jax.devices()`` spans every host: each
process builds only its addressable shards (``jax.make_array_from_callback``;
every process computes the same deterministic design) and the results are
gathered with ``multihost_utils.process_allgather``.  Process 0 writes the files.

Outputs: ``<out_dir>/<name>.h5`` (parameters and every output array),
``<name>.csv`` (parameters and scalar outputs, one row per point) and
``<name>.png`` (each scalar output against each parameter).  While the sweep
runs, ``<name>.partial.h5`` and ``<name>.partial.csv`` grow chunk by chunk
(flushed after each; HDF5 attributes ``complete = False``, ``points_done`` of
``points_total``), so a sweep that is interrupted (Ctrl-C, a killed job) keeps
the points it finished, and the files of an earlier run of the same name are
untouched.  At the end they are marked complete and renamed to ``<name>.h5`` and
``<name>.csv`` (:func:`write` goes the same way, in one append).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.calibrate.optimize import NAN_CAUSE
from particlejax.calibrate.spaces import ParameterSpace
from particlejax.core import ParameterError, check_integer
from particlejax.core.validation import check_out_dir, is_plain_file_name

DESIGNS = ("grid", "lhs", "sobol")


def _check_design(space: ParameterSpace, kind: str, n) -> list[int] | None:
    """Refuse an unknown design ``kind`` or a bad ``n``; a grid's points per axis (else None)."""
    if kind not in DESIGNS:
        raise ParameterError(f"design must be one of {DESIGNS}; got {kind!r}")
    if kind == "grid":
        per_axis = [n] * space.size if np.isscalar(n) else list(n)
        if len(per_axis) != space.size:
            raise ParameterError(f"grid n must be one integer, or one per axis for {space.size} parameters; got {n!r}")
        for axis, v in enumerate(per_axis):  # 2.5 points per axis is a typo, not a request for 2
            check_integer("grid n" if np.isscalar(n) else f"grid n[{axis}]", v, 1)
        return per_axis
    if not np.isscalar(n):
        raise ParameterError(f"n must be an integer >= 1 for a {kind} design; got {n!r}")
    check_integer(f"n (points of the {kind} design)", n, 1)
    return None


def design_points(space: ParameterSpace, kind: str = "sobol", n: int | Sequence[int] = 64, seed: int = 0) -> dict[str, np.ndarray]:
    """Design points in physical units: dict name -> (M,).

    ``grid``: ``n`` points per axis (an int, or one per parameter), M = prod(n);
    ``lhs``: Latin hypercube of ``n`` points (``scipy.stats.qmc.LatinHypercube``);
    ``sobol``: scrambled Sobol sequence of ``n`` points (a power of 2 is best balanced).
    Log-transformed parameters are sampled uniformly in log space (a ``log`` parameter needs ``low > 0``).
    Grid axes include both bounds, also of ``logit`` parameters: a sweep's range is the closed
    ``[low, high]`` (the open logit bounds only restrict the optimiser's transform).
    """
    per_axis = _check_design(space, kind, n)
    # None drew a fresh design in each process (rows then mis-paired under jax.distributed); -1 raised scipy's error
    check_integer("seed", seed, 0)
    if kind == "grid":
        axes = [np.linspace(0.0, 1.0, int(v)) if v > 1 else np.array([0.5]) for v in per_axis]
        unit = np.array(list(itertools.product(*axes)), dtype=float)
    else:
        from scipy.stats import qmc

        sampler = qmc.LatinHypercube(d=space.size, seed=seed) if kind == "lhs" else qmc.Sobol(d=space.size, scramble=True, seed=seed)
        unit = sampler.random(int(n))
    return space.from_unit(unit)


@dataclasses.dataclass
class SweepResult:
    """Design points and outputs (host arrays, first axis = point)."""

    params: dict[str, np.ndarray]
    outputs: dict[str, np.ndarray]
    design: str
    n_devices: int
    n_processes: int
    chunk_size: int
    units: dict[str, str] = dataclasses.field(default_factory=dict)  # of parameters and outputs, by name ("" or absent: none)
    files: dict[str, str] = dataclasses.field(default_factory=dict)  # what sweep(out_dir=...) wrote: {"h5", "csv", "png"}: path

    @property
    def n_points(self) -> int:
        return len(next(iter(self.params.values())))

    def scalar_outputs(self) -> dict[str, np.ndarray]:
        return {k: v for k, v in self.outputs.items() if v.ndim == 1}


def _csv_number(value: np.generic) -> str:
    """The shortest text that reads back as exactly ``value`` in its own dtype (numpy's ``str``): ``0.1`` for a
    float32 0.1, as many digits as a float64 needs to read back exactly, as ``targets.save_csv`` writes. (``.9g`` wrote float32 0.1 as
    ``0.100000001`` and cut float64 values to 9 digits.) A boolean is written 0 / 1."""
    return str(int(value)) if value.dtype == np.bool_ else str(value)


def _mesh(devices):
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.asarray(devices), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())


def sweep(
    fn: Callable[[Mapping[str, jax.Array]], Mapping[str, jax.Array] | jax.Array],
    space: ParameterSpace,
    design: str = "sobol",
    n: int | Sequence[int] = 64,
    *,
    chunk_size: int = 64,
    seed: int = 0,
    points: Mapping[str, np.ndarray] | None = None,
    devices: Sequence | None = None,
    out_dir: str | os.PathLike | None = None,
    name: str = "sweep",
    progress: bool | None = None,
    plot: bool = True,
    batch_fn: Callable[[Mapping[str, jax.Array]], Mapping[str, jax.Array] | jax.Array] | None = None,
    check: Callable[[Mapping[str, np.ndarray]], None] | None = None,
    units: Mapping[str, str] | None = None,
    x: np.ndarray | None = None,
    x_unit: str = "",
) -> SweepResult:
    """Evaluate ``fn`` over a design of ``space`` (see the module docstring).

    Args:
      fn: pure jittable function of a dict of scalars; returns an array or a dict of arrays.
      space: the swept parameters.
      design, n, seed: the design (:func:`design_points`); ignored when ``points`` is given.
      chunk_size: points per compiled vmapped program (rounded up to a multiple of the device count).
      devices: devices of the batch mesh (default: all ``jax.devices()``, every host's under ``jax.distributed``).
      out_dir: write ``<name>.h5``, ``<name>.csv`` and (``plot``) ``<name>.png`` there (process 0 only).
      batch_fn: optional batched form of ``fn`` (dict of (B,) arrays -> outputs with a leading B axis),
        used instead of ``jax.vmap(fn)``; for DEM scenes ``CurveModel.batch_curves`` makes one
        neighbour-list decision per step for the whole chunk (see :mod:`particlejax.calibrate.batching`).
      check: optional host-side check of all the points (dict of (M,) arrays) before anything is
        computed, raising :class:`ParameterError`; for a scene, ``check=model.check_values`` refuses
        points it cannot run (a DEM scene's unstable time step), which inside the vmapped program
        would give finite nonsense.
      units: units of the outputs by name; with the parameters' units (``Parameter.unit``) they go to
        ``SweepResult.units``, the HDF5 datasets' ``unit`` attributes and the CSV header (``name [unit]``,
        the format of :mod:`particlejax.calibrate.targets`).
      x, x_unit: the abscissa of curve outputs (a scene's ``model.x``), written to the HDF5 as ``x``.

    ``points`` (dict of equal-length arrays) must give exactly the parameters of ``space``, each inside
    its closed range ``[low, high]``; ``out_dir`` is checked before anything is computed.

    Points whose outputs hold NaN/Inf (a run that blew up, or a scene whose fixed-capacity neighbour table
    overflowed) keep their rows in the result and the files; a ``RuntimeWarning`` says how many and where.
    """
    check_integer("chunk_size", chunk_size, 1)
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ParameterError("devices must be a non-empty list of jax devices (default: jax.devices()); got []")
    if out_dir is not None:
        check_out_dir(out_dir)
        check_output_name(name)
    pts = _checked_points(space, design, n, seed, points, check)
    matrix = np.stack([pts[k] for k in space.names], -1).astype(np.asarray(jnp.zeros(())).dtype)
    m = matrix.shape[0]
    n_dev = len(devices)
    chunk = int(math.ceil(min(chunk_size, max(m, 1)) / n_dev)) * n_dev
    batch_sharding, _ = _mesh(devices)
    single = {"wrapped": False}

    def point_fn(row):
        out = fn(space.to_dict(row))
        if not isinstance(out, Mapping):
            single["wrapped"] = True
            out = {"output": out}
        return dict(out)

    def chunk_fn(rows):
        if batch_fn is None:
            return jax.vmap(point_fn)(rows)
        out = batch_fn(space.to_dict(rows))
        if not isinstance(out, Mapping):
            single["wrapped"] = True
            out = {"output": out}
        return dict(out)

    compiled = jax.jit(chunk_fn, in_shardings=batch_sharding, out_shardings=batch_sharding)
    multi = jax.process_count() > 1
    outputs: dict[str, list[np.ndarray]] = {}
    bar = None
    if progress or (progress is None and sys.stderr.isatty() and m > chunk):
        from tqdm.auto import tqdm

        bar = tqdm(total=m, unit="pt", desc=name, dynamic_ncols=True)
    param_units = {p.name: p.unit for p in space.parameters if p.unit}
    design_name = design if points is None else "points"

    def result_of(arrays, lo, hi):  # points lo..hi-1 and their outputs
        all_units = dict(param_units)
        all_units.update({k: str(u) for k, u in (units or {}).items() if u and k in arrays})
        return SweepResult({k: v[lo:hi] for k, v in pts.items()}, arrays, design_name, n_dev, jax.process_count(), chunk,
                           all_units)

    files = _SweepFiles(out_dir, name, m, x, x_unit) if out_dir is not None and jax.process_index() == 0 else None
    done = 0
    try:
        for start in range(0, m, chunk):
            block = matrix[start:start + chunk]
            used = block.shape[0]
            if used < chunk:  # pad with the last point: same compiled program
                block = np.concatenate([block, np.repeat(block[-1:], chunk - used, axis=0)])
            arr = jax.make_array_from_callback(block.shape, batch_sharding, lambda idx, b=block: b[idx])
            result = compiled(arr)
            if multi:
                from jax.experimental import multihost_utils

                result = multihost_utils.process_allgather(result, tiled=True)
            rows = {k: np.asarray(v)[:used] for k, v in result.items()}
            clash = sorted(set(rows) & set(space.names))
            if clash:  # before anything is written: a second column of the same name, the parameter's unit lost
                raise ParameterError(f"sweep {name!r}: outputs {clash} have the names of parameters; the CSV and HDF5 "
                                     f"would hold two columns of one name: rename the outputs")
            if start == 0:
                _check_output_names(name, rows, space, units)
            for k, v in rows.items():
                outputs.setdefault(k, []).append(v)
            if files is not None:
                files.append(result_of(rows, start, start + used))
            done = start + used
            if bar is not None:
                bar.update(used)
    except BaseException:
        if files is not None:
            files.close()  # what was appended stays, flushed, under the partial names
            if 0 < done < m:
                print(f"sweep {name!r} stopped after {done} of {m} points; those are in {files.paths['h5']} "
                      f"(attribute complete = False) and {files.paths['csv']}", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.close()
    res = result_of({k: np.concatenate(v) for k, v in outputs.items()}, 0, m)
    bad = np.zeros(m, bool)
    for v in res.outputs.values():
        if np.issubdtype(v.dtype, np.inexact):
            bad |= ~np.all(np.isfinite(v.reshape(m, -1)), axis=1)
    if np.any(bad):  # kept (as NaN/Inf) in the results and files: a row per design point
        first = {k: float(pts[k][np.argmax(bad)]) for k in space.names}
        warnings.warn(f"sweep {name!r}: {int(bad.sum())} of {m} points gave NaN/Inf outputs (the first at {first}): "
                      f"{NAN_CAUSE}", RuntimeWarning, stacklevel=2)
    if files is not None:
        res.files = files.finish(res, plot)
    return res


def _final_paths(out_dir, name: str, plot: bool) -> dict[str, str]:
    """The files a finished sweep leaves: ``<name>.h5``, ``<name>.csv`` and, with ``plot``, ``<name>.png`` (drawn
    when the sweep has scalar outputs); the one spelling for :meth:`_SweepFiles.finish` and the dry-run plan."""
    kinds = ("h5", "csv") + (("png",) if plot else ())
    return {kind: os.path.join(os.fspath(out_dir), f"{name}.{kind}") for kind in kinds}


class _SweepFiles:
    """The HDF5 and CSV files of a sweep: ``<name>.partial.h5`` / ``.partial.csv`` grow by each
    :meth:`append` and are flushed (see the module docstring); :meth:`finish` marks them complete and
    renames them to ``<name>.h5`` / ``<name>.csv`` (and draws the PNG)."""

    def __init__(self, out_dir, name: str, total: int, x=None, x_unit: str = ""):
        self.out_dir, self.name = os.fspath(out_dir), name
        os.makedirs(self.out_dir, exist_ok=True)
        self.paths = {kind: os.path.join(self.out_dir, f"{name}.partial.{kind}") for kind in ("h5", "csv")}
        self.total, self.done, self.x, self.x_unit = total, 0, x, x_unit
        self.h5 = self.csv = None

    def append(self, block: SweepResult) -> None:
        import h5py

        if self.h5 is None:
            self.h5 = h5py.File(self.paths["h5"], "w")
            self.h5.attrs.update(design=block.design, n_devices=block.n_devices, n_processes=block.n_processes,
                                 chunk_size=block.chunk_size, complete=False, points_done=0, points_total=self.total)
            for group, arrays in (("parameters", block.params), ("outputs", block.outputs)):
                g = self.h5.create_group(group)
                for k, v in arrays.items():
                    g.create_dataset(k, shape=(0,) + v.shape[1:], maxshape=(None,) + v.shape[1:], dtype=v.dtype, chunks=True)
                    if block.units.get(k):
                        g[k].attrs["unit"] = block.units[k]
            if self.x is not None:
                self.h5.create_dataset("x", data=np.asarray(self.x))
                if self.x_unit:
                    self.h5["x"].attrs["unit"] = self.x_unit
            self.csv = open(self.paths["csv"], "w", encoding="utf-8")
            cols = list(block.params) + list(block.scalar_outputs())
            self.csv.write(",".join(_label(c, block.units) for c in cols) + "\n")
        n = block.n_points
        for group, arrays in (("parameters", block.params), ("outputs", block.outputs)):
            for k, v in arrays.items():
                ds = self.h5[group][k]
                ds.resize(self.done + n, axis=0)
                ds[self.done:] = v
        self.done += n
        self.h5.attrs["points_done"] = self.done
        self.h5.flush()
        columns = list(block.params.values()) + list(block.scalar_outputs().values())
        columns = [np.asarray(c) for c in columns]
        self.csv.write("".join(",".join(_csv_number(c[i]) for c in columns) + "\n" for i in range(n)))
        self.csv.flush()

    def close(self) -> None:
        for f in (self.h5, self.csv):
            if f is not None:
                f.close()
        self.h5 = self.csv = None

    def finish(self, result: SweepResult, plot: bool) -> dict[str, str]:
        """Mark the files complete, rename them to their final names and draw ``result``'s PNG; returns the paths."""
        self.h5.attrs["complete"] = True
        self.close()
        final = _final_paths(self.out_dir, self.name, plot)
        paths = {}
        for kind, partial in self.paths.items():
            paths[kind] = final[kind]
            os.replace(partial, paths[kind])
        if plot and result.scalar_outputs():
            paths["png"] = final["png"]
            _plot(result, paths["png"])
        return paths


def _check_output_names(name: str, rows: Mapping[str, np.ndarray], space: ParameterSpace, units) -> None:
    """Before anything is written: every CSV header cell reads back as itself, and every unit labels an output.

    A name holding ',' wrote a header of more cells than the rows (load_curves refused the file), and a unit
    for a misspelt or absent output was dropped silently."""
    from particlejax.calibrate.targets import _check_label

    for column in list(space.names) + list(rows):
        _check_label(f"sweep {name!r}: column name", column, unit=False)
    unknown = sorted(set(units or {}) - set(rows))
    if unknown:
        where = [k for k in unknown if k in space.names]
        hint = f"; a parameter's unit is its Parameter.unit ({where})" if where else ""
        raise ParameterError(f"sweep {name!r}: units name no output: {unknown} (outputs: {sorted(rows)}){hint}")
    for key, unit in (units or {}).items():
        if unit:
            _check_label(f"sweep {name!r}: unit of {key!r}", str(unit), unit=True)


def _label(name: str, units: Mapping[str, str]) -> str:
    """``name [unit]`` (the targets' CSV header form), or ``name`` without a unit."""
    return f"{name} [{units[name]}]" if units.get(name) else name


def _checked_points(space: ParameterSpace, design: str, n, seed: int, points: Mapping | None,
                    check: Callable[[Mapping[str, np.ndarray]], None] | None) -> dict[str, np.ndarray]:
    """The points :func:`sweep` evaluates (the design's, or ``points`` checked against the space's closed ranges),
    refused when ``check`` refuses them."""
    if points is None:
        pts = design_points(space, design, n, seed)  # inside [low, high]: from_unit clips the rounding at the ends
    else:
        pts = _given_points(space, points)
        try:
            space.check(pts, closed=True)
        except ParameterError as err:
            raise ParameterError(f"points: {err} (the range of the sweep's space)") from None
    if check is not None:
        try:
            check(pts)
        except ParameterError as err:
            raise ParameterError(f"points of the {design if points is None else 'given'} design: {err}") from None
    return pts


def _given_points(space: ParameterSpace, points: Mapping) -> dict[str, np.ndarray]:
    missing, unknown = sorted(set(space.names) - set(points)), sorted(set(points) - set(space.names))
    if missing or unknown:
        raise ParameterError(f"points must give exactly the parameters {space.names}; missing {missing}, unknown {unknown}")
    pts = {k: np.atleast_1d(np.asarray(points[k], float)) for k in space.names}
    lengths = {k: v.shape for k, v in pts.items()}
    if any(v.ndim != 1 for v in pts.values()) or len(set(lengths.values())) != 1:
        raise ParameterError(f"points must be 1-D arrays of equal length; got shapes {lengths}")
    if not len(next(iter(pts.values()))):  # before out_dir is created: zero points crashed writing the files
        raise ParameterError(f"points must hold at least one point; got {lengths}")
    return pts


def write(result: SweepResult, out_dir: str | os.PathLike, name: str = "sweep", *, plot: bool = True,
          x: np.ndarray | None = None, x_unit: str = "") -> dict[str, str]:
    """HDF5 (everything), CSV (parameters + scalar outputs) and PNG (scalar outputs vs parameters).

    Units (``result.units``) are the datasets' ``unit`` attributes and ``[unit]`` in the CSV header.
    The files are those of a sweep (:class:`_SweepFiles`), written in one append.
    """
    check_output_name(name)
    files = _SweepFiles(out_dir, name, result.n_points, x, x_unit)
    files.append(result)
    return files.finish(result, plot)


def _plot(result: SweepResult, path: str) -> None:
    """Each scalar output against each parameter, one panel per pair."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scalars = result.scalar_outputs()
    names = list(result.params)
    fig, axes = plt.subplots(len(scalars), len(names), figsize=(3.2 * len(names), 2.6 * len(scalars)), squeeze=False)
    for i, (out_name, values) in enumerate(scalars.items()):
        for j, p in enumerate(names):
            ax = axes[i][j]
            ax.scatter(result.params[p], values, s=8)
            ax.set_xlabel(_label(p, result.units))
            ax.set_ylabel(_label(out_name, result.units))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def load(path: str | os.PathLike) -> SweepResult:
    import h5py

    with h5py.File(os.fspath(path), "r") as f:
        units = {k: str(v.attrs["unit"]) for group in ("parameters", "outputs") for k, v in f[group].items() if "unit" in v.attrs}
        return SweepResult({k: np.asarray(v) for k, v in f["parameters"].items()},
                           {k: np.asarray(v) for k, v in f["outputs"].items()},
                           str(f.attrs["design"]), int(f.attrs["n_devices"]), int(f.attrs["n_processes"]), int(f.attrs["chunk_size"]),
                           units)


# ---------------------------------------------------------------------------- TOML front end
def _summaries(model) -> tuple[str, ...]:
    """The scalar summaries of each curve: max / final / mean against time; against a space coordinate (the
    fluid channels' velocity profiles u(y)) max and mean only, since the last point is just a wall node."""
    return ("max", "final", "mean") if model.x_name == "time" else ("max", "mean")


def _model_units(model) -> dict[str, str]:
    """Units of :func:`_model_fn`'s outputs: each curve's, also of its summaries."""
    return {f"{k}{suffix}": u for k, u in model.units.items() for suffix in ("", *(f"_{s}" for s in _summaries(model))) if u}


def _model_fn(model, batched: bool = False):
    """Sweep function of a scene: full curves plus the summaries of each (:func:`_summaries`; scalars go to the CSV).

    ``batched=True``: the same for a dict of (B,) arrays through ``model.curves_batched``.
    """
    fixed = dict(model.truth)
    summaries = {"max": lambda c: jnp.max(c, axis=-1), "final": lambda c: c[..., -1], "mean": lambda c: jnp.mean(c, axis=-1)}
    wanted = _summaries(model)

    def fn(values):
        merged = {k: jnp.broadcast_to(jnp.asarray(v, jnp.zeros(()).dtype), jnp.shape(next(iter(values.values()))))
                  for k, v in fixed.items()}
        merged.update(values)
        curves = model.curves_batched(merged) if batched else model.curves(merged)
        out = {}
        for k, c in curves.items():
            out[k] = c
            out.update({f"{k}_{s}": summaries[s](c) for s in wanted})
        return out

    return fn


CONFIG_TABLES = {  # allowed keys of each table of a sweep config (top level: these and "model")
    "model_options": None,  # the scene's keyword arguments
    "design": ("kind", "n", "chunk_size", "seed"),
    "parameters": None,  # one [parameters.<name>] table per swept parameter
    "output": ("dir", "name", "plot"),
    "distributed": ("coordinator_address", "num_processes", "process_id"),
}


def _table(config: Mapping, key: str) -> dict:
    """``config[key]`` as a dict (empty when absent), refused unless it is a table of the allowed keys."""
    value = config.get(key, {})
    if not isinstance(value, Mapping):
        raise ParameterError(f"[{key}] must be a table; got {key} = {value!r}")
    allowed = CONFIG_TABLES[key]
    unknown = [] if allowed is None else sorted(set(value) - set(allowed))
    if unknown:
        raise ParameterError(f"[{key}]: unknown keys {unknown} (allowed: {list(allowed)})")
    return dict(value)


def check_config(config: Mapping) -> None:
    """Refuse unknown top-level keys or tables of a sweep config, naming them and the allowed ones."""
    allowed = ["model", *CONFIG_TABLES]
    unknown = sorted(set(config) - set(allowed))
    if unknown:
        raise ParameterError(f"sweep config: unknown keys or tables {unknown} (allowed: {allowed})")


def _is_number(value) -> bool:
    """A TOML number (int or float), not a boolean (``true`` is an int to Python) or a string."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _kind(value) -> str:
    return {bool: " (a boolean)", str: " (a string)"}.get(type(value), "")


def check_number(name: str, value) -> None:
    """Raise :class:`ParameterError` unless ``value`` is an int or float (a bool or a string like ``"1.0"``
    would pass numpy's conversion in the range checks and fail later, or silently read as 1.0)."""
    if not _is_number(value):
        raise ParameterError(f"{name} must be a number; got {value!r}{_kind(value)}")


def _wants_number(param) -> bool:
    """Whether a scene keyword takes a number: annotated ``float``/``int`` (``from __future__`` annotations are
    strings), else a numeric default."""
    ann = param.annotation
    if isinstance(ann, str):
        kinds = {a.strip() for a in ann.split("|")}
        if kinds & {"float", "int"}:
            return True
    elif ann in (float, int):
        return True
    return _is_number(param.default)


def _check_option(key: str, value, param) -> None:
    """Refuse a ``[model_options]`` value of the wrong TOML type, naming it: a number where the scene takes a
    number, a list of numbers where its default is one (``times``), a table of numbers for a ``truth`` /
    ``initial`` (default None), a boolean where it takes a boolean."""
    where = f"[model_options] {key}"
    default = param.default
    if value is None and default is None:  # (a Python config; TOML has no null) the scene's own default
        return
    if _wants_number(param):
        check_number(where, value)
    elif isinstance(default, bool):
        if not isinstance(value, bool):
            raise ParameterError(f"{where} must be true or false; got {value!r}")
    elif isinstance(default, (tuple, list)) and default and all(_is_number(v) for v in default):
        if not isinstance(value, (tuple, list)):
            raise ParameterError(f"{where} must be a list of numbers; got {value!r}{_kind(value)}")
        for i, v in enumerate(value):
            check_number(f"{where}[{i}]", v)
    elif default is None:  # truth / initial: a table of parameter values
        # truth = 0.5 raised a raw TypeError, and truth = {} (or 0) silently gave the scene's default
        if not isinstance(value, Mapping) or not value:
            raise ParameterError(f"{where} must be a non-empty table of parameter values ({key} = {{ name = value, "
                                 f"... }}; leave it out for the scene's default); got {value!r}{_kind(value)}")
        for k, v in value.items():
            check_number(f"{where}.{k}", v)


def _scene_options(factory, model_name: str, options: Mapping) -> dict:
    """``options`` checked against the scene's keywords: every key one of them, every value of its type."""
    import inspect

    params = inspect.signature(factory).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return dict(options)
    allowed = [n for n, p in params.items() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ParameterError(f"[model_options]: unknown options {unknown} of model {model_name!r} (allowed: {allowed})")
    for key, value in options.items():
        _check_option(key, value, params[key])
    return dict(options)


def _check_bounds(entries: Mapping) -> None:
    """``low`` / ``high`` of each ``[parameters.<name>]`` must be TOML numbers (``ParameterSpace.from_config``
    converts with ``float``: ``low = true`` read as 1.0, ``low = "0.3"`` as 0.3)."""
    for name, spec in entries.items():
        if isinstance(spec, Mapping):
            for key in ("low", "high"):
                if key in spec:
                    check_number(f"[parameters.{name}] {key}", spec[key])


def check_output_name(name, what: str = "name") -> None:
    """Raise :class:`ParameterError` unless ``name`` is a plain file name: the sweep writes ``<dir>/<name>.h5``
    etc., so a directory part (``"sub/bounce"``: h5py's FileNotFoundError after the first chunk) or ``..``
    (``"../escape"``: files outside ``dir``) is refused before anything runs."""
    if not isinstance(name, str) or not name.strip():
        raise ParameterError(f"{what} must be a non-empty file name; got {name!r}")
    if not is_plain_file_name(name):
        raise ParameterError(f"{what} must be a plain file name without a path separator or '..' (the files are "
                             f"<dir>/<name>.h5, .csv, .png; put sub-directories in the output dir); got {name!r}")


def _fit_space_to_model(space: ParameterSpace, model, where: Callable[[str], str]) -> ParameterSpace:
    """``space`` checked against a scene's own: every name a parameter of ``model``, every range ``[low, high]``
    inside the model's closed bounds (a scene runs at the ends of its optimiser's open ``logit`` range; a grid
    includes both ends), a ``unit`` only repeating the model's; returned with the model's units, and with the
    model's transform where the space's was left out (``Parameter.transform_given``: a config table without
    ``transform`` sampled a log stiffness uniformly, most points in its top decade).
    ``where(name)`` names a parameter in the messages (``[parameters.<name>]`` for a TOML config)."""
    unknown = [k for k in space.names if k not in model.space.names]
    if unknown:
        raise ParameterError(f"parameters {unknown} are not parameters of model {model.name!r} (allowed: {model.space.names})")
    fitted = []
    for p in space.parameters:
        own = model.space[p.name]
        if p.unit and p.unit != own.unit:  # values are in the model's units: a unit can only repeat it
            raise ParameterError(f"{where(p.name)} unit = {p.unit!r}, but model {model.name!r} takes {p.name} in "
                                 f"{own.unit or 'no unit'!r}; give the bounds in that unit (or leave unit out)")
        try:
            own.check(np.array([p.low, p.high]), closed=True)
        except ParameterError as err:
            raise ParameterError(f"{where(p.name)} low = {p.low:g}, high = {p.high:g} leaves the range of model "
                                 f"{model.name!r}: {err}") from None
        # inside the model's range, [low, high] is valid for its transform too (a log one's low > 0 there)
        transform = p.transform if p.transform_given else own.transform
        fitted.append(dataclasses.replace(p, unit=own.unit, transform=transform, transform_given=True))
    return ParameterSpace(fitted)


def sweep_model(
    model,
    space: ParameterSpace,
    design: str = "sobol",
    n: int | Sequence[int] = 64,
    *,
    chunk_size: int = 64,
    seed: int = 0,
    points: Mapping[str, np.ndarray] | None = None,
    devices: Sequence | None = None,
    out_dir: str | os.PathLike | None = None,
    name: str | None = None,
    progress: bool | None = None,
    plot: bool = True,
) -> SweepResult:
    """Sweep a calibration scene (a :class:`~particlejax.calibrate.scenes.CurveModel`) over ``space``.

    What ``particlejax sweep CONFIG.toml`` runs.  The outputs are the scene's curves on ``model.x`` and the
    max / final / mean of each (of a profile against y: max / mean); the model's parameters that ``space``
    leaves out stay at ``model.truth``.  Unlike a bare ``sweep(model.curves, ...)`` it also refuses, before
    anything runs: a ``space`` parameter the model does not have, a range ``[low, high]`` outside the model's
    closed bounds, a ``unit`` other than the model's, and design points the scene cannot run
    (``model.check_values``: a DEM scene's unstable time step, a bouncing sphere sinking through its floor, an
    SPH viscosity that would cut the step).  The chunks run through ``model.curves_batched``, and the files
    carry the units of the parameters, the curves and ``x``.  A parameter whose ``transform`` a config table
    left out (``ParameterSpace.from_config``, ``Parameter.transform_given = False``) is sampled with the model's
    transform (log-uniform for a stiffness).  ``name`` defaults to ``model.name``; the other arguments are
    :func:`sweep`'s.
    """
    space = _fit_space_to_model(space, model, lambda p: f"space parameter {p!r}:")
    return sweep(_model_fn(model), space, design, n, chunk_size=chunk_size, seed=seed, points=points, devices=devices,
                 out_dir=out_dir, name=model.name if name is None else name, progress=progress, plot=plot,
                 batch_fn=_model_fn(model, batched=True), check=model.check_values, units=_model_units(model),
                 x=model.x, x_unit=model.x_unit)


def scene_factories() -> dict[str, Callable]:
    """The scenes a sweep config can name (``model = "..."``): the DEM scenes of
    :data:`particlejax.calibrate.scenes.MODELS` and the fluid channels of :mod:`particlejax.calibrate.fluids`
    (the MD calibration samples ensembles on the host, so it has no vmappable curves to sweep)."""
    from particlejax.calibrate import fluids, scenes

    return {**scenes.MODELS, "lbm_channel": fluids.lbm_channel, "sph_channel": fluids.sph_channel}


def run_config(config: Mapping, *, dry_run: bool = False) -> tuple[SweepResult | None, dict[str, str]]:
    """Run the sweep described by a parsed TOML config (see docs/calibration.md, "Sweeps") with :func:`sweep_model`.

    Everything (keys, design, bounds against the model's, the output directory, the points the scene
    cannot run) is checked before the sweep runs.  ``dry_run=True`` does all of that and stops: it returns
    ``(None, plan)`` with ``plan`` the model, the number of points, each parameter's drawn range, the
    transforms they are sampled with (``"transforms"``) and the files the sweep would write, and computes and
    writes nothing (a config checked before a cluster job).
    """
    check_config(config)
    factories = scene_factories()
    model_name = config.get("model")
    if not isinstance(model_name, str) or model_name not in factories:  # a list raised a raw TypeError (unhashable)
        raise ParameterError(f"model must be one of {sorted(factories)}; got {model_name!r}")
    options = _scene_options(factories[model_name], model_name, _table(config, "model_options"))
    entries = _table(config, "parameters")
    if not entries:
        raise ParameterError("the config needs a [parameters.<name>] table with low/high (and transform) per swept parameter")
    _check_bounds(entries)
    space = ParameterSpace.from_config(entries)
    d = _table(config, "design")
    kind = d.get("kind", "sobol")
    n = d.get("n", 64)
    chunk_size, seed = d.get("chunk_size", 64), d.get("seed", 0)
    check_integer("[design] chunk_size", chunk_size, 1)
    check_integer("[design] seed", seed, 0)
    out = _table(config, "output")
    out_dir = out.get("dir", "sweep_output")
    name = out.get("name", model_name)
    plot = out.get("plot", True)
    if not isinstance(out_dir, str) or not out_dir:
        raise ParameterError(f"[output] dir must be a non-empty string; got dir={out_dir!r}")
    check_output_name(name, "[output] name")
    if not isinstance(plot, bool):
        raise ParameterError(f"[output] plot must be true or false; got {plot!r}")
    check_out_dir(out_dir, "[output] dir")
    _check_design(space, kind, n)  # before the scene is built; sweep draws the points
    model = factories[model_name](**options)
    config_space, space = space, _fit_space_to_model(space, model, lambda p: f"[parameters.{p}]")
    if dry_run:
        pts = _checked_points(space, kind, n, seed, None, model.check_values)
        files = list(_final_paths(out_dir, name, plot).values())
        ranges = {_label(k, {k: space[k].unit}): f"{v.min():.6g} .. {v.max():.6g}" for k, v in pts.items()}
        # how each range is sampled (log-uniform or uniform); a left-out transform is the model's
        given = {p.name: p.transform_given for p in config_space.parameters}
        transforms = ", ".join(f"{p.name} {p.transform}" + ("" if given[p.name] else " (the model's)")
                               for p in space.parameters)
        plan = {"model": model_name, "design": kind, "points": str(len(next(iter(pts.values())))), **ranges,
                "transforms": transforms, "would write": ", ".join(files)}
        return None, plan
    result = sweep_model(model, space, kind, n, chunk_size=chunk_size, seed=seed, out_dir=out_dir, name=name, plot=plot)
    return result, result.files


def main_from_toml(path: str | os.PathLike, *, dry_run: bool = False) -> int:
    """``particlejax sweep CONFIG.toml [--dry-run]``: run the sweep, print where the results went (``dry_run``:
    check everything, print the plan, run nothing); returns the exit code."""
    import tomllib

    path = os.fspath(path)
    if not os.path.exists(path):
        raise ParameterError(f"sweep config {path!r} does not exist")
    try:
        with open(path, "rb") as fh:
            config = tomllib.load(fh)
    except OSError as err:  # a directory: a raw IsADirectoryError traceback before
        raise ParameterError(f"cannot read sweep config {path!r}: {err.strerror}") from None
    except UnicodeDecodeError:
        raise ParameterError(f"sweep config {path!r} is not UTF-8 text (a TOML file)") from None
    except tomllib.TOMLDecodeError as err:
        raise ParameterError(f"sweep config {path!r} is not valid TOML: {err}") from None
    try:
        check_config(config)
        dist = _table(config, "distributed")
        if dist:
            missing = [k for k in CONFIG_TABLES["distributed"] if k not in dist]
            if missing:
                raise ParameterError(f"[distributed] needs {list(CONFIG_TABLES['distributed'])}; missing {missing}")
            check_integer("[distributed] num_processes", dist["num_processes"], 1)
            check_integer("[distributed] process_id", dist["process_id"], 0)
            # checked here, not left to jax.distributed.initialize (a dry run passed them; a real run would wait)
            if dist["process_id"] >= dist["num_processes"]:
                raise ParameterError(f"[distributed] process_id must be in [0, num_processes - 1 = {dist['num_processes'] - 1}]; "
                                     f"got {dist['process_id']}")
            address = dist["coordinator_address"]
            host, _, port = address.rpartition(":") if isinstance(address, str) else ("", "", "")
            if not host or not port.isdigit():
                raise ParameterError(f"[distributed] coordinator_address must be a 'host:port' string; got {address!r}")
        if dist and not dry_run:  # a dry run checks the table but joins no cluster (it would wait for the others)
            jax.distributed.initialize(coordinator_address=dist["coordinator_address"],
                                       num_processes=int(dist["num_processes"]), process_id=int(dist["process_id"]))
        result, paths = run_config(config, dry_run=dry_run)
    except ParameterError as err:  # the file in front of the key
        raise ParameterError(f"sweep config {path!r}: {err}") from None
    if result is None:  # a dry run, in this process alone
        print(f"sweep config {path!r} checked (dry run: nothing computed or written)")
        for key, value in paths.items():
            print(f"  {key}: {value}")
        return 0
    if jax.process_index() == 0:
        print(f"swept {result.n_points} points ({result.design}) of {list(result.params)} on {result.n_devices} device(s), "
              f"{result.n_processes} process(es), chunks of {result.chunk_size}")
        for kind, p in paths.items():
            print(f"  {kind}: {p}")
    return 0
