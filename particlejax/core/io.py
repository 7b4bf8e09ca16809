"""Trajectory I/O: H5MD 1.1 files written incrementally, resumable checkpoints, XDMF sidecars.

Layout written by :class:`H5MDWriter` (H5MD 1.1, https://nongnu.org/h5md/h5md.html)::

    /h5md                      version = [1, 1]
      author                   name (fixed-length string, as H5MD asks)
      creator                  name, version
      modules/units            version = [1, 0], with ``units``: "unit" attributes (ASCII) on the datasets
    /particles/<group>
      box                      dimension, boundary = ["periodic" | "none"] * D
        edges/{step,time,value}  value (F, D), written with every frame; step and time hard-linked
                                 to position's (H5MD 1.1's box rule)
      <key>/{step,time,value}  one time-dependent element per per-particle frame key,
                               value (F, N, ...), chunked, resizable along axis 0
    /observables/<name>/{step,time,value}   frame keys "observables/<name>", value (F, ...)
    /parameters                attrs: "__json__" (the whole nested dict as JSON) and one
                               flat attribute per leaf ("contact.normal_stiffness"; a numeric
                               table such as (N, 3) positions is one array)
    /checkpoint                not part of H5MD (readers ignore it): the full state pytree
      slot_a/leaf_0000 ...     of the last chunk, double-buffered; attr "current" names the
      slot_b/leaf_0000 ...     complete slot

Frames are appended chunk by chunk and the runner calls :meth:`H5MDWriter.flush`
after every chunk, so a run that is killed leaves a file that opens and holds
every flushed frame (the file is not SWMR: SWMR files need ``h5clear`` after a
crash before ordinary readers such as MDAnalysis accept them).

The checkpoint is written into the slot that is *not* current, flushed, and only
then declared current, so a kill in the middle of a checkpoint leaves the
previous one intact.  ``H5MDWriter(path, mode="a")`` reopens such a file, drops
frames written after the current checkpoint and continues appending;
:func:`read_checkpoint_into` rebuilds the state from it, so
``run(..., resume=path, output=H5MDWriter(path, mode="a"))`` continues the run
and reproduces the uninterrupted trajectory bit for bit.
"""

from __future__ import annotations

import json
import math
import os
import weakref
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from typing import Any

import h5py
import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core.validation import ParameterError, SimulationError

__all__ = [
    "H5MDWriter",
    "read_trajectory",
    "read_checkpoint",
    "read_checkpoint_into",
    "write_xdmf",
]

_OBSERVABLE_PREFIX = "observables/"
_BOX_EDGES = "box/edges"
_RESULT_KEYS = frozenset({"step", "time", "observables", "parameters", "checkpoint_step"})  # read_trajectory's
_ASCII = h5py.string_dtype("ascii")
_JSON_ATTR = "__json__"
_MAX_ATTR_BYTES = 16_000  # larger parameter values become datasets (HDF5 object headers hold ~64 KiB)
_MAX_REALLOCATIONS = 8

# Writers open in this process, by real path: readers reuse their handle (after a flush)
# instead of opening the file a second time with different locking flags.
_OPEN_WRITERS: "weakref.WeakValueDictionary[str, H5MDWriter]" = weakref.WeakValueDictionary()


def frame_steps(steps: Any) -> np.ndarray:
    """``steps`` as a 1-D int64 array, refusing values that are not whole numbers (``astype`` would store
    step 0.4 as 0 and 1.6 as 1)."""
    raw = np.asarray(steps).reshape(-1)
    if raw.dtype.kind not in "iu":
        try:
            values = raw.astype(np.float64)
        except (TypeError, ValueError):
            raise ParameterError(f"steps must be integers; got {raw.tolist()[:4]}") from None
        if not np.all(np.isfinite(values) & (values == np.round(values))):
            raise ParameterError(f"steps must be integers; got {raw.tolist()[:4]}")
    return raw.astype(np.int64)


def rows_kept_on_resume(stored_steps: np.ndarray, checkpoint: int | None, first_step: int) -> int:
    """How many of a reopened (mode "a") file's frames stay when frames from ``first_step`` on arrive.

    A resumed run rewrites the frames past its checkpoint (a run killed after flushing frames but before its next
    checkpoint leaves some), so the stored frames at or after its first new step go -- when that first step is
    past ``checkpoint``.  Otherwise every frame stays (and :func:`check_frame_steps` refuses a step that is not
    after the last).  Dropping them at the first append, not on opening, keeps a file that is only reopened (or
    appended to past its last step) whole."""
    n = int(stored_steps.shape[0])
    if checkpoint is None or first_step <= checkpoint:
        return n
    return int(np.searchsorted(stored_steps, first_step, side="left"))


def check_frame_steps(steps: np.ndarray, times: np.ndarray, path: str | None = None, last_step: int | None = None,
                      last_time: float | None = None) -> None:
    """The step rule of the runner's writers (H5MDWriter, lbm.io.GridWriter): ``times`` one per step, finite
    and not decreasing (H5MD: monotonically increasing; equal times are allowed because a float32 clock can
    stall over a step), steps strictly increasing within a call and after ``last_step``, the file's last
    (a rerun from step 0 without ``resume`` would store every step twice), times not before ``last_time``."""
    n = steps.shape[0]
    if times.shape != (n,):
        raise ParameterError(f"times must have shape ({n},) like steps; got {times.shape}")
    if not np.all(np.isfinite(times)):
        raise ParameterError(f"times must be finite; got {times.tolist()[:4]}")
    if np.any(np.diff(steps) <= 0):
        raise ParameterError(f"steps must increase strictly within a call; got {steps.tolist()}")
    if np.any(np.diff(times) < 0):
        raise ParameterError(f"times must not decrease within a call; got {times.tolist()}")
    if n and last_step is not None and steps[0] <= last_step:
        raise ParameterError(
            f"frames must be appended in increasing step order: {path} already ends at step {last_step}, got step "
            f"{int(steps[0])} (resume with run(..., resume=...) or open the file with mode='w' to start over)"
        )
    if n and last_time is not None and times[0] < last_time:
        raise ParameterError(f"times must not decrease: {path} already ends at time {last_time:g}, got time {times[0]:g}")


def _version() -> str:
    try:
        from particlejax import __version__

        return str(__version__)
    except Exception:  # pragma: no cover - partial installs
        return "unknown"


# --------------------------------------------------------------------------- writer


class H5MDWriter:
    """Incremental H5MD 1.1 trajectory writer; also the runner's checkpoint store.

    Args:
      path: the ``.h5`` file.
      dimension: spatial dimension D (1, 2 or 3); read from the file in mode "a".
      box_edges: box edge lengths, shape (D,) (or (D, D) edge vectors), or None
        when the domain is unbounded.  Stored as the time-dependent element
        ``box/edges`` (one row per frame: that is what MDAnalysis reads).  A
        frame key ``"box/edges"`` overrides it frame by frame (moving walls).
      periodic: per-axis periodicity (a bool broadcasts); default all False.
      group: particle group name under ``/particles``.
      attrs: parameters and scene description (nested dict of numbers, strings,
        lists, arrays) stored under ``/parameters`` so the file describes itself.
      mode: "w" creates (truncates) the file; "a" reopens a file written by an
        interrupted run and appends; the first frames appended, if they start past
        its last checkpoint but not past its last frame (a resumed run), replace the
        frames from their step on; a file only reopened keeps every frame (a missing
        file is created as with "w").
      units: optional H5MD ``unit`` attributes: frame key -> unit string, plus
        "time" (every time dataset) and "length" (position and box edges unless
        given explicitly), e.g. ``{"length": "nm", "time": "ps", "velocity": "nm ps-1"}``.
      compression: h5py compression filter for the value datasets ("gzip", "lzf" or None).
      xdmf: write the XDMF sidecar (``<path stem>.xdmf``) on :meth:`close` (2D and 3D; XDMF has no
        1-D geometry, so a 1-D file gets none).
      author: the ``/h5md/author`` name.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        dimension: int | None = None,
        box_edges: Any = None,
        periodic: Any = None,
        group: str = "all",
        attrs: Mapping[str, Any] | None = None,
        mode: str = "w",
        units: Mapping[str, str] | None = None,
        compression: str | None = None,
        xdmf: bool = True,
        author: str = "particlejax",
    ) -> None:
        if mode not in ("w", "a"):
            raise ParameterError(f"mode must be 'w' (new file) or 'a' (resume an existing file); got {mode!r}")
        if not isinstance(group, str) or not group or "/" in group:
            raise ParameterError(f"group must be a non-empty name without '/'; got {group!r}")
        if compression not in (None, "gzip", "lzf"):
            raise ParameterError(f"compression must be None, 'gzip' or 'lzf'; got {compression!r}")
        # checked before mode "w" truncates an existing file (these raised raw h5py errors after it)
        if not isinstance(author, str) or not author:
            raise ParameterError(f"author must be a non-empty string; got {author!r}")
        if units is not None and (not isinstance(units, Mapping) or not all(
                isinstance(k, str) and k and isinstance(v, str) for k, v in units.items())):
            raise ParameterError(f"units must map frame keys ('time', 'length', 'velocity', ...) to unit strings, "
                                 f"e.g. {{'length': 'nm'}}; got {units!r}")
        bad_units = {k: v for k, v in (units or {}).items() if not v.isascii()}
        if bad_units:  # the H5MD units module stores ASCII strings (h5py would raise mid-write)
            raise ParameterError(f"units must be ASCII strings (H5MD's units module), e.g. 'A' or 'um'; got {bad_units}")
        self.path = os.fspath(path)
        self.group = group
        self.compression = compression
        self.xdmf = bool(xdmf)
        self.units = dict(units or {})
        self._keys: tuple[str, ...] | None = None
        self._file: h5py.File | None = None
        self.truncated = False
        self._reopened_checkpoint: int | None = None  # mode "a": frames past it go at the first append
        if mode == "a" and os.path.exists(self.path):
            self._open_existing(dimension, box_edges, periodic, attrs)
        else:
            self._create(dimension, box_edges, periodic, attrs, author)
        _OPEN_WRITERS[os.path.realpath(self.path)] = self

    # ---- file creation / reopening

    def _create(self, dimension, box_edges, periodic, attrs, author) -> None:
        self.dimension = _check_dimension(dimension)
        self.periodic = _check_periodic(periodic, self.dimension)
        self.box_edges = _check_edges(box_edges, self.dimension, self.periodic)
        parameters = _parameters_json(attrs)
        self.truncated = os.path.exists(self.path)  # an older file at path was emptied (resume then has nothing)
        try:
            f = h5py.File(self.path, "w")
        except OSError as err:
            raise ParameterError(f"path {self.path!r} cannot be created as an HDF5 file: {err}") from None
        self._file = f
        h5md = f.create_group("h5md")
        h5md.attrs["version"] = np.array([1, 1], dtype=np.int32)
        # H5MD 1.1: fixed-length strings with a scalar dataspace (h5py writes a str as variable-length)
        h5md.create_group("author").attrs["name"] = np.bytes_(str(author).encode("utf-8"))
        creator = h5md.create_group("creator")
        creator.attrs["name"] = np.bytes_(b"particlejax")
        creator.attrs["version"] = np.bytes_(_version().encode("utf-8"))
        if self.units:  # the units module (H5MD 1.1 modules/units: version 1.0, "unit" attributes on the datasets)
            module = h5md.create_group("modules/units")
            module.attrs["version"] = np.array([1, 0], dtype=np.int32)
            module.attrs["system"] = np.bytes_(b"custom")
        box = f.create_group(f"particles/{self.group}/box")
        box.attrs["dimension"] = np.int32(self.dimension)
        box.attrs["boundary"] = np.array([b"periodic" if p else b"none" for p in self.periodic], dtype="S8")
        _write_parameters(f.create_group("parameters"), attrs, parameters)
        f.flush()

    def _open_existing(self, dimension, box_edges, periodic, attrs) -> None:
        try:
            f = h5py.File(self.path, "a")
        except OSError as err:
            raise ParameterError(f"path {self.path!r} cannot be reopened for appending (not an HDF5 file, or open elsewhere): {err}") from None
        self._file = f
        try:
            box = f[f"particles/{self.group}/box"]
        except KeyError:
            f.close()
            raise ParameterError(f"{self.path} has no particle group {self.group!r} to append to (group must match the interrupted run)") from None
        self.dimension = int(box.attrs["dimension"])
        self.periodic = tuple(_decode(b) == "periodic" for b in box.attrs["boundary"])
        if dimension is not None and int(dimension) != self.dimension:
            f.close()
            raise ParameterError(f"dimension={dimension} does not match the file being resumed ({self.dimension})")
        if periodic is not None and _check_periodic(periodic, self.dimension) != self.periodic:
            f.close()
            raise ParameterError(f"periodic={periodic!r} does not match the file being resumed ({self.periodic})")
        if attrs is not None:
            stored = _read_parameters_json(f)
            if stored is not None and stored != _parameters_json(attrs):
                f.close()
                raise ParameterError(
                    f"attrs differ from the parameters stored in {self.path}: a resumed run must use the same scene and parameters"
                )
        if box_edges is not None:
            self.box_edges = _check_edges(box_edges, self.dimension, self.periodic)
            framed = [k for k, e in _elements(f, self.group).items() if e["step"].shape[0]]
            if "edges" not in box and framed:
                f.close()
                raise ParameterError(
                    f"box_edges given, but {self.path} holds frames of {framed[0]!r} without box edges: their rows "
                    "would belong to other steps; resume without box_edges (as the interrupted run was written)")
        elif "edges" in box and "value" in box["edges"] and box["edges/value"].shape[0]:
            self.box_edges = np.asarray(box["edges/value"][-1])
        else:
            self.box_edges = None
        self._reopened_checkpoint = _checkpoint_step(f)
        elements = _elements(f, self.group)
        if self.units and elements:  # the file's units stay (elements are made once); different ones would label nothing
            stored = _stored_units(elements)
            differ = {k: (v, stored.get(k)) for k, v in self.units.items() if stored.get(k) != v}
            if differ:
                f.close()
                shown = ", ".join(f"{k}: {v!r} (file: {w!r})" for k, (v, w) in sorted(differ.items()))
                raise ParameterError(f"units differ from those stored in {self.path}: {shown}; a resumed run must use "
                                     "the file's units (or pass units=None)")
        keys = tuple(k for k in elements if k != _BOX_EDGES)
        if keys:
            self._keys = tuple(sorted(keys))
        f.flush()

    # ---- the runner's interface

    def append_frames(self, steps: Any, times: Any, frames: Mapping[str, Any]) -> None:
        """Append F frames: ``steps`` (F,) ints, ``times`` (F,), ``frames[key]`` (F, ...) arrays."""
        f = self._require_open()
        steps = frame_steps(steps)
        try:
            times = np.asarray(times, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ParameterError(f"times must be numbers; got {times!r}") from None
        n = steps.shape[0]
        check_frame_steps(steps, times)
        if n == 0:
            return
        keys = tuple(sorted(k for k in frames if k != _BOX_EDGES))
        if not keys:
            raise ParameterError("frames must hold at least one quantity (e.g. 'position')")
        if self._keys is not None and keys != self._keys:
            raise ParameterError(
                f"frame keys changed: the file holds {list(self._keys)}, this call gives {list(keys)}; every frame must save the same quantities"
            )
        values: dict[str, np.ndarray] = {}
        for key in keys:
            if key in _RESULT_KEYS:  # read_trajectory's own keys: a frame named 'time' replaced the time axis
                raise ParameterError(f"frames[{key!r}]: {sorted(_RESULT_KEYS)} are the names read_trajectory gives "
                                     "the step and time axes, observables, parameters and checkpoint; rename it")
            if key == "box" or key.startswith("box/"):
                raise ParameterError(f"frames[{key!r}]: 'box' is the H5MD box group; its only time-dependent "
                                     "element is 'box/edges' (the box edges per frame)")
            inside = [k for k in keys if key.startswith(k + "/")]
            if inside:  # it would be written inside that element's group, where no reader looks
                raise ParameterError(f"frames[{key!r}] would be stored inside the element {inside[0]!r}; "
                                     "give it a name of its own")
            arr = np.asarray(frames[key])
            if arr.dtype == np.bool_:
                arr = arr.astype(np.uint8)  # H5MD has no bool; 0/1 keeps XDMF and other readers happy
            # ml_dtypes (bfloat16, float8_*, int4: registered user dtypes, isbuiltin == 2) are stored as opaque bytes
            # or fail mid-write (after the elements sorted before them); not converted: that would change precision
            if arr.dtype.kind not in "biufc" or arr.dtype.isbuiltin == 2:
                raise ParameterError(f"frames[{key!r}] has dtype {arr.dtype}, which HDF5 cannot store as numbers (allowed: "
                                     "bool, integer, float16/32/64, complex); cast it, e.g. to float32, before saving")
            if arr.ndim == 0 or arr.shape[0] != n:
                raise ParameterError(f"frames[{key!r}] must have {n} frames on axis 0 like steps; got shape {arr.shape}")
            if 0 in arr.shape[1:]:  # h5py refused its chunk shape with a raw ValueError
                raise ParameterError(f"frames[{key!r}] has an empty axis (shape {arr.shape}): a frame needs at least "
                                     "one particle and one component")
            if not key.startswith(_OBSERVABLE_PREFIX) and arr.ndim < 2:
                raise ParameterError(
                    f"frames[{key!r}] has shape {arr.shape}: per-particle quantities need (F, N, ...); name scalars 'observables/{key}'"
                )
            if key in ("position", "velocity", "force") and arr.ndim == 3 and arr.shape[2] != self.dimension:
                raise ParameterError(f"frames[{key!r}] has {arr.shape[2]} components per particle, but the file's box has "
                                     f"dimension {self.dimension}: make the writer with dimension={arr.shape[2]}")
            values[key] = arr
        if _BOX_EDGES in frames:
            values[_BOX_EDGES] = _check_edge_frames(frames[_BOX_EDGES], n, self.dimension)
        elif self.box_edges is not None:
            values[_BOX_EDGES] = np.broadcast_to(self.box_edges, (n, *self.box_edges.shape))
        else:
            # no fixed edges to fill in: the box rows of the earlier calls would no longer line up with the frames
            # (a reader pairs row k of every element)
            edges = f.get(self._element_path(_BOX_EDGES))
            held = edges["step"].shape[0] if isinstance(edges, h5py.Group) and "step" in edges else 0
            if held:
                raise ParameterError(
                    f"frames['box/edges'] is missing, but the file holds {held} frames of 'box/edges': every frame of a "
                    "file must save the same quantities; give frames['box/edges'] with every call (or make the writer "
                    "with box_edges=... for a fixed box)")
        if self._keys is None:  # a unit for no element was dropped silently (a typo such as "velocty")
            unused = sorted(set(self.units) - {"time", "length", _BOX_EDGES} - set(keys))
            if unused:
                raise ParameterError(f"units has keys {unused} that are not 'time', 'length' or a frame key "
                                     f"({list(keys)}): they would be ignored")
        # every check before the first write: a refused call leaves the file as it was (it used to write the
        # elements sorted before the bad one, and the file then refused every later frame as a repeated step)
        for key, arr in values.items():
            self._check_element(f, key, steps, times, arr)
        self._keys = keys
        if self._reopened_checkpoint is not None:  # the first frames of a resumed run replace those past its start
            for element in _elements(f, self.group).values():
                keep = self._rows_kept(element, int(steps[0]))
                for name in ("step", "time", "value"):  # a hard-linked step/time may be short already
                    if element[name].shape[0] > keep:
                        element[name].resize(keep, axis=0)
            self._reopened_checkpoint = None
        for key, arr in values.items():
            self._append_element(f, key, steps, times, arr)

    def write_checkpoint(self, state: Any) -> None:
        """Store the full state pytree (all leaves) as the resume point, replacing the previous one."""
        f = self._require_open()
        flat, _ = jax.tree_util.tree_flatten_with_path(state)
        try:
            step = int(np.asarray(state.step_count))
        except Exception:  # reopening in mode "a" keeps the frames up to this step: -1 dropped them all
            raise ParameterError("write_checkpoint needs a state with a concrete integer step_count (the step it "
                                 f"resumes from); got {getattr(state, 'step_count', 'no step_count')!r}") from None
        time = _scalar(getattr(state, "time", math.nan), float)
        f.flush()  # the frames appended before this checkpoint reach the file first
        root = f.require_group("checkpoint")
        current = _decode(root.attrs.get("current", ""))
        slot_name = "slot_b" if current == "slot_a" else "slot_a"
        slot = root.require_group(slot_name)
        paths, dtypes, weak, impls = [], [], [], []
        for i, (keypath, leaf) in enumerate(flat):
            data, dtype, impl = _leaf_to_numpy(leaf)
            name = f"leaf_{i:04d}"
            if name in slot and slot[name].shape == data.shape and slot[name].dtype == data.dtype:
                slot[name][()] = data
            else:
                if name in slot:
                    del slot[name]
                slot.create_dataset(name, data=data)
            paths.append(jax.tree_util.keystr(keypath))
            dtypes.append(dtype)
            weak.append(bool(getattr(leaf, "weak_type", isinstance(leaf, (bool, int, float, complex)))))
            impls.append(impl)
        for name in list(slot):
            if name.startswith("leaf_") and int(name[5:]) >= len(flat):
                del slot[name]
        slot.attrs["step"] = np.int64(step)
        slot.attrs["time"] = np.float64(time)
        slot.attrs["n_leaves"] = np.int64(len(flat))
        slot.attrs["paths"] = json.dumps(paths)
        slot.attrs["dtypes"] = json.dumps(dtypes)
        slot.attrs["weak_types"] = json.dumps(weak)
        slot.attrs["key_impls"] = json.dumps(impls)
        f.flush()  # the new slot is complete on disk before it is declared current
        root.attrs["current"] = slot_name
        root.attrs["step"] = np.int64(step)

    def flush(self) -> None:
        """Push everything to the file: after this, a killed process leaves a readable file."""
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        """Flush, write the XDMF sidecar (if enabled and there are 2D or 3D positions) and close."""
        if self._file is None:
            return
        f = self._file
        has_positions = f"particles/{self.group}/position/value" in f
        f.flush()
        f.close()
        self._file = None
        _OPEN_WRITERS.pop(os.path.realpath(self.path), None)
        if self.xdmf and has_positions and self.dimension in (2, 3):  # XDMF has no 1-D geometry
            write_xdmf(self.path, group=self.group)

    def __enter__(self) -> "H5MDWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- conveniences

    @property
    def n_frames(self) -> int:
        f = self._require_open()
        elements = _elements(f, self.group)
        for key in ("position", *sorted(elements)):
            if key in elements:
                return int(elements[key]["step"].shape[0])
        return 0

    @property
    def checkpoint_step(self) -> int | None:
        return _checkpoint_step(self._require_open())

    # ---- internals

    def _require_open(self) -> h5py.File:
        if self._file is None:
            raise SimulationError(f"H5MDWriter for {self.path} is closed")
        return self._file

    def _element_path(self, key: str) -> str:
        if key.startswith(_OBSERVABLE_PREFIX):
            name = key[len(_OBSERVABLE_PREFIX) :]
            if not name:
                raise ParameterError("observable names must not be empty ('observables/<name>')")
            return f"observables/{name}"
        return f"particles/{self.group}/{key}"

    def _check_element(self, f: h5py.File, key: str, steps, times, arr: np.ndarray) -> None:
        """Refuse frames that the element ``key`` cannot take: another per-frame shape, steps or times not past
        its last, or a new element in a file whose other elements already hold frames (its rows would belong
        to other steps: a reader pairs row k of every element)."""
        path = self._element_path(key)
        if path not in f:
            held = {name: element["step"].shape[0] for name, element in _elements(f, self.group).items()}
            held = {name: count for name, count in held.items() if count}
            if held:
                name, count = next(iter(held.items()))
                raise ParameterError(
                    f"frames[{key!r}] is new, but the file already holds {count} frames of {name!r} without it: "
                    "every frame of a file must save the same quantities (box_edges included); write to a new file")
            return
        element = f[path]
        value = element["value"]
        if value.shape[1:] != arr.shape[1:]:
            raise ParameterError(
                f"frames[{key!r}] has per-frame shape {arr.shape[1:]} but the file holds {value.shape[1:]} "
                "(the number of particles must stay fixed in one file)"
            )
        old = self._rows_kept(element, int(steps[0]))
        check_frame_steps(steps, times, path, int(element["step"][old - 1]) if old else None,
                          float(element["time"][old - 1]) if old else None)

    def _rows_kept(self, element: h5py.Group, first_step: int) -> int:
        """The element's frames that stay when frames from ``first_step`` on are appended (:func:`rows_kept_on_resume`)."""
        rows = element["value"].shape[0]
        if self._reopened_checkpoint is None:
            return rows
        return rows_kept_on_resume(element["step"][:rows], self._reopened_checkpoint, first_step)

    def _append_element(self, f: h5py.File, key: str, steps, times, arr: np.ndarray) -> None:
        path = self._element_path(key)
        n = steps.shape[0]
        if path not in f:
            element = f.create_group(path)
            position = self._element_path("position")
            if key == _BOX_EDGES and position in f and f[position]["value"].shape[0] == n:
                # H5MD 1.1: the box's step and time "exactly match those of the corresponding position groups, which
                # must be accomplished by hard-linking the respective datasets" (position is appended first)
                element["step"] = f[position]["step"]
                element["time"] = f[position]["time"]
                time_ds = element["time"]
            else:
                element.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(1024,))
                time_ds = element.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(1024,))
            value = element.create_dataset(
                "value",
                shape=(0, *arr.shape[1:]),
                maxshape=(None, *arr.shape[1:]),
                dtype=arr.dtype,
                chunks=_chunk_shape(arr.shape[1:], arr.dtype.itemsize),
                compression=self.compression,
            )
            if "time" in self.units and "unit" not in time_ds.attrs:
                time_ds.attrs.create("unit", self.units["time"], dtype=_ASCII)
            unit = self.units.get(key)
            if unit is None and key in ("position", _BOX_EDGES):
                unit = self.units.get("length")
            if unit is not None:
                value.attrs.create("unit", unit, dtype=_ASCII)  # the units module: variable-length ASCII
        element = f[path]
        old = element["value"].shape[0]
        for name, data in (("step", steps), ("time", times), ("value", arr)):
            if element[name].shape[0] >= old + n:  # a step/time hard-linked to position's, grown with it already
                continue
            element[name].resize(old + n, axis=0)
            element[name][old : old + n] = data


def _chunk_shape(frame_shape: tuple[int, ...], itemsize: int) -> tuple[int, ...]:
    """About 1 MiB per chunk: several small frames per chunk, or a slice of one large frame."""
    target = 1 << 20
    frame_shape = tuple(max(1, d) for d in frame_shape)
    frame_bytes = int(np.prod(frame_shape, dtype=np.int64)) * itemsize
    if frame_bytes <= target:
        return (int(min(1024, max(1, target // frame_bytes))), *frame_shape)
    row_bytes = frame_bytes // frame_shape[0]
    rows = int(max(1, min(frame_shape[0], target // max(row_bytes, 1))))
    return (1, rows, *frame_shape[1:])


def _check_dimension(dimension) -> int:
    if dimension is None or isinstance(dimension, bool) or not isinstance(dimension, (int, np.integer)) or not 1 <= dimension <= 3:
        raise ParameterError(f"dimension must be an integer in [1, 3]; got {dimension!r}")
    return int(dimension)


def _check_periodic(periodic, dimension: int) -> tuple[bool, ...]:
    if periodic is None:
        return (False,) * dimension
    if isinstance(periodic, (bool, np.bool_)):
        return (bool(periodic),) * dimension
    values = tuple(bool(p) for p in np.asarray(periodic).reshape(-1))
    if len(values) != dimension:
        raise ParameterError(f"periodic must be a bool or {dimension} bools (one per axis); got {periodic!r}")
    return values


def _check_edges(box_edges, dimension: int, periodic: tuple[bool, ...]) -> np.ndarray | None:
    if box_edges is None:
        if any(periodic):
            raise ParameterError("box_edges is required when any axis is periodic (the period is the box edge)")
        return None
    try:
        edges = np.asarray(box_edges, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError(f"box_edges must be numbers, shape ({dimension},) or ({dimension}, {dimension}); "
                             f"got {box_edges!r}") from None
    if edges.shape not in ((dimension,), (dimension, dimension)):
        raise ParameterError(f"box_edges must have shape ({dimension},) or ({dimension}, {dimension}); got {edges.shape}")
    diagonal = edges if edges.ndim == 1 else np.linalg.norm(edges, axis=1)
    if not np.all(np.isfinite(edges)) or np.any(diagonal <= 0):
        raise ParameterError(f"box_edges must be finite with edge lengths in (0, inf); got {edges.tolist()}")
    return edges


def _check_edge_frames(value, n: int, dimension: int) -> np.ndarray:
    """A ``"box/edges"`` frame key: ``(F, D)`` edge lengths or ``(F, D, D)`` edge vectors, finite, lengths > 0."""
    try:
        edges = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError(f"frames['box/edges'] must be numbers; got {value!r}") from None
    if edges.shape not in ((n, dimension), (n, dimension, dimension)):
        raise ParameterError(f"frames['box/edges'] must have shape ({n}, {dimension}) or ({n}, {dimension}, {dimension}) "
                             f"(one row of edges per frame); got {edges.shape}")
    lengths = edges if edges.ndim == 2 else np.linalg.norm(edges, axis=2)
    if not np.all(np.isfinite(edges)) or np.any(lengths <= 0):
        raise ParameterError(f"frames['box/edges'] must be finite with edge lengths in (0, inf); got {edges.tolist()[:2]}")
    return edges


def _scalar(value, kind):
    try:
        return kind(np.asarray(value))
    except Exception:
        return kind(-1) if kind is int else math.nan


def _decode(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _stored_units(elements: Mapping[str, h5py.Group]) -> dict[str, str]:
    """The ``unit`` attributes of a file's elements, keyed as the writer's ``units`` ("time", "length", frame keys)."""
    out: dict[str, str] = {}
    for key, element in elements.items():
        unit = element["value"].attrs.get("unit")
        if unit is not None:
            out[key] = _decode(unit)
        if "unit" in element["time"].attrs:
            out["time"] = _decode(element["time"].attrs["unit"])
    if "position" in out:
        out["length"] = out["position"]
    return out


def _elements(f: h5py.File, group: str) -> dict[str, h5py.Group]:
    """Time-dependent elements, keyed like frame keys ("position", "observables/energy", "box/edges")."""
    found: dict[str, h5py.Group] = {}

    def visit(prefix: str, node: h5py.Group, key_prefix: str) -> None:
        for name, child in node.items():
            if not isinstance(child, h5py.Group):
                continue
            key = f"{key_prefix}{name}"
            if isinstance(child.get("value"), h5py.Dataset) and isinstance(child.get("step"), h5py.Dataset):
                found[key] = child
            else:
                visit(f"{prefix}/{name}", child, key + "/")

    if f"particles/{group}" in f:
        visit(f"particles/{group}", f[f"particles/{group}"], "")
    if "observables" in f:
        visit("observables", f["observables"], _OBSERVABLE_PREFIX)
    return found


# --------------------------------------------------------------------------- parameters


def _json_default(value):
    if isinstance(value, (np.ndarray, jax.Array)):
        return np.asarray(value).tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(type(value).__name__)


def _parameters_json(attrs) -> str | None:
    if attrs is None:
        return None
    if not isinstance(attrs, Mapping):
        raise ParameterError(f"attrs must be a dict of parameters; got {type(attrs).__name__}")

    def check_names(table: Mapping, where: str) -> None:  # HDF5 has no empty attribute name
        for key, value in table.items():
            if not isinstance(key, (str, int)) or isinstance(key, bool) or key == "":
                raise ParameterError(f"attrs{where} keys must be non-empty strings; got {key!r}")
            if isinstance(value, Mapping):
                check_names(value, f"{where}[{key!r}]")

    check_names(attrs, "")
    try:
        return json.dumps(attrs, default=_json_default, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise ParameterError(f"attrs must hold only numbers, strings, bools, lists, arrays and dicts: {err}") from None


def _numeric_table(value) -> np.ndarray | None:
    """``value`` (nested lists) as one rectangular numeric array, or None (ragged, strings, tables)."""
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError):
        return None
    return arr if arr.dtype.kind in "biuf" else None


def _flatten(attrs: Mapping[str, Any], prefix: str = ""):
    for key, value in attrs.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            yield from _flatten(value, name + ".")
        elif isinstance(value, (list, tuple)) and any(isinstance(v, (Mapping, list, tuple, str)) for v in value):
            table = _numeric_table(value)
            if table is not None:  # (N, 3) positions: one array, not N attributes (quadratic in N: 17 s at 20000)
                yield name, table
            else:
                yield from _flatten({str(i): v for i, v in enumerate(value)}, name + ".")
        else:
            yield name, value


def _write_parameters(group: h5py.Group, attrs, text: str | None) -> None:
    if attrs is None:
        return
    if len(text) > _MAX_ATTR_BYTES:
        group.create_dataset(_JSON_ATTR, data=text, dtype=h5py.string_dtype())
    else:
        group.attrs[_JSON_ATTR] = text
    for name, value in _flatten(attrs):
        if value is None:
            continue
        if isinstance(value, str):
            data: Any = value
        else:
            data = np.asarray(value)
            if data.dtype == object or data.dtype.kind not in "biufc":
                continue  # kept in the JSON only
        if isinstance(data, np.ndarray) and data.nbytes > _MAX_ATTR_BYTES:
            group.create_dataset(name.replace("/", "_"), data=data)
        else:
            group.attrs[name] = data


def _read_parameters_json(f: h5py.File) -> str | None:
    if "parameters" not in f:
        return None
    group = f["parameters"]
    if _JSON_ATTR in group.attrs:
        return _decode(group.attrs[_JSON_ATTR])
    if _JSON_ATTR in group:
        return _decode(group[_JSON_ATTR][()])
    return None


# --------------------------------------------------------------------------- checkpoints


def _leaf_to_numpy(leaf) -> tuple[np.ndarray, str, str | None]:
    """(data HDF5 can store, dtype name, PRNG key implementation or None)."""
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(leaf)), str(dtype), str(jax.random.key_impl(leaf))
    # the dtype JAX gives the leaf, as the resume check (_leaf_dtype) sees it: a Python or numpy leaf of a custom
    # state was saved as int64/float64 and its own run refused to resume from it ("has dtype int64, template int32")
    arr = jnp.asarray(leaf)
    data = np.asarray(arr)
    if data.dtype.kind not in "biufc":  # bfloat16, float8...: store the raw bits
        data = data.view(np.dtype(f"u{data.dtype.itemsize}"))
    return data, str(arr.dtype), None


def _checkpoint_step(f: h5py.File) -> int | None:
    if "checkpoint" not in f or "current" not in f["checkpoint"].attrs:
        return None
    slot = f["checkpoint"][_decode(f["checkpoint"].attrs["current"])]
    return int(slot.attrs["step"])


def _read_checkpoint_from(f: h5py.File, path: str) -> dict[str, Any]:
    if "checkpoint" not in f or "current" not in f["checkpoint"].attrs:
        writer = _OPEN_WRITERS.get(os.path.realpath(path))
        if writer is not None and getattr(writer, "truncated", False):
            raise ParameterError(
                f"resume file {path} is open in an H5MDWriter opened in mode 'w', which truncated it (a new file) "
                f"before its checkpoint could be read: the interrupted run's frames are gone. To continue a run, "
                f"open its file with H5MDWriter(path, mode='a'), which keeps the frames up to the last checkpoint"
            )
        raise ParameterError(
            f"resume file {path} holds no checkpoint (the run was interrupted before its first chunk finished): start it again without resume"
        )
    slot = f["checkpoint"][_decode(f["checkpoint"].attrs["current"])]
    n = int(slot.attrs["n_leaves"])
    return {
        "step": int(slot.attrs["step"]),
        "time": float(slot.attrs["time"]),
        "leaves": [slot[f"leaf_{i:04d}"][()] for i in range(n)],
        "paths": json.loads(_decode(slot.attrs["paths"])),
        "dtypes": json.loads(_decode(slot.attrs["dtypes"])),
        "weak_types": json.loads(_decode(slot.attrs["weak_types"])),
        "key_impls": json.loads(_decode(slot.attrs["key_impls"])),
    }


def _open_for_reading(path: str):
    """(h5py file, whether we must close it); reuses a writer open in this process."""
    writer = _OPEN_WRITERS.get(os.path.realpath(path))
    if writer is not None and writer._file is not None:
        writer._file.flush()
        return writer._file, False
    if not os.path.exists(path):
        raise ParameterError(f"file {path!r} does not exist")
    try:  # locking off: a file being written by another process can still be read after its flush
        return h5py.File(path, "r", locking=False), True
    except OSError:
        pass
    try:  # already open in this process with locking on: HDF5 wants matching flags
        return h5py.File(path, "r"), True
    except OSError as err:
        raise ParameterError(f"file {path!r} is not a readable HDF5 file: {err}") from None


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The raw checkpoint: step, time, leaves (numpy), and per-leaf path, dtype, weak type, key impl."""
    path = os.fspath(path)
    f, close = _open_for_reading(path)
    try:
        return _read_checkpoint_from(f, path)
    finally:
        if close:
            f.close()


def _leaf_dtype(leaf) -> str:
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return str(dtype)
    return str(jnp.asarray(leaf).dtype)


def _restore_leaf(data: np.ndarray, dtype: str, weak: bool, impl: str | None):
    if impl is not None:
        return jax.random.wrap_key_data(jnp.asarray(data), impl=impl)
    target = jnp.dtype(dtype)
    if data.dtype != target:
        data = data.view(target)  # raw bits of a non-numpy dtype
    if weak:
        try:
            from jax._src.lax.lax import _convert_element_type

            return _convert_element_type(data, target, weak_type=True)
        except Exception:  # private API moved: a strong type only costs one retrace
            pass
    return jnp.asarray(data, dtype=target)


def read_checkpoint_into(path: str | os.PathLike, template: Any) -> Any:
    """Rebuild a state from the checkpoint in ``path`` with the structure of ``template``.

    ``template`` is a state of the same scene (e.g. the freshly initialised one);
    its static fields and tree structure are used, its leaf values are not.  When
    the interrupted run had grown a buffer (neighbour-list capacity), the saved
    leaves are larger than the template's. A state with a ``fit_checkpoint(shapes)``
    method (the DEM, clump, SPH and MD states: :func:`particlejax.core.pytree.fit_buffer_widths`) is given
    the saved shapes once; any other has ``template.reallocated()`` called (up to
    8 times) until the shapes agree.
    """
    path = os.fspath(path)
    saved = read_checkpoint(path)
    saved_shapes = [tuple(np.shape(x)) for x in saved["leaves"]]
    for i, impl in enumerate(saved["key_impls"]):
        if impl is not None:  # key data carries a trailing key-size axis
            saved_shapes[i] = saved_shapes[i][:-1]
    if hasattr(template, "fit_checkpoint") and len(jax.tree_util.tree_leaves(template)) == len(saved_shapes):
        template = template.fit_checkpoint(saved_shapes)  # one exact step; the loop below then only checks
    for attempt in range(_MAX_REALLOCATIONS + 1):
        flat, treedef = jax.tree_util.tree_flatten_with_path(template)
        paths = [jax.tree_util.keystr(k) for k, _ in flat]
        if len(flat) != len(saved["leaves"]) or paths != saved["paths"]:
            # name the difference, not two lists of dozens of leaves
            only_saved = [p for p in saved["paths"] if p not in paths]
            only_template = [p for p in paths if p not in saved["paths"]]
            diff = "; ".join([f"leaves only in the checkpoint {only_saved}"] * bool(only_saved)
                             + [f"leaves only in the template {only_template}"] * bool(only_template))
            diff = diff or f"the same leaves in another order ({saved['paths']})"
            raise ParameterError(
                f"checkpoint in {path} was written by a different kind of state: {diff}. Resume with a state of the "
                f"same scene, built with the same physics switched on (friction, rotation, walls, thermostat chain); "
                f"a checkpoint written by an older particlejax whose state had other fields cannot be resumed"
            )
        for name, leaf, dtype in zip(paths, (l for _, l in flat), saved["dtypes"]):
            if _leaf_dtype(leaf) != dtype:
                raise ParameterError(
                    f"checkpoint leaf {name} has dtype {dtype} but the template's is {_leaf_dtype(leaf)} "
                    "(resume inside the same precision scope as the interrupted run)"
                )
        shapes = [tuple(np.shape(jax.random.key_data(l)))[:-1] if impl else tuple(np.shape(l)) for (_, l), impl in zip(flat, saved["key_impls"])]
        if shapes == saved_shapes:
            break
        mismatched = [(n, s, t) for n, s, t in zip(paths, saved_shapes, shapes) if s != t]
        grown_past = any(len(s) != len(t) or any(b > a for a, b in zip(s, t)) for _, s, t in mismatched)
        if attempt == _MAX_REALLOCATIONS or grown_past or not hasattr(template, "reallocated"):
            detail = "; ".join(f"{n}: checkpoint {s}, template {t}" for n, s, t in mismatched[:4])
            raise ParameterError(
                f"checkpoint in {path} does not fit the template state ({detail}); "
                f"tried {attempt} reallocations. Resume with the state of the same scene (same particle count)"
            )
        template = template.reallocated()
    leaves = [
        _restore_leaf(data, dtype, weak, impl)
        for data, dtype, weak, impl in zip(saved["leaves"], saved["dtypes"], saved["weak_types"], saved["key_impls"])
    ]
    return jax.tree_util.tree_unflatten(treedef, leaves)


# --------------------------------------------------------------------------- reader


def read_trajectory(path: str | os.PathLike, group: str = "all") -> dict[str, Any]:
    """Read a trajectory into numpy arrays.

    Returns ``{"step": (F,), "time": (F,), "<key>": (F, N, ...) for every
    per-particle element, "observables": {name: (F, ...)}, "box": {"dimension",
    "boundary", "edges" ((F, D) or None)}, "parameters": dict, "checkpoint_step":
    int or None}``.  The file may belong to a run still in progress (frames up
    to its last flush) or to a killed one.
    """
    path = os.fspath(path)
    f, close = _open_for_reading(path)
    try:
        if f"particles/{group}" not in f:
            raise ParameterError(f"{path} has no particle group {group!r}; groups: {list(f.get('particles', {}))}")
        elements = _elements(f, group)
        out: dict[str, Any] = {"observables": {}}
        # the frames' steps: of the positions, else of any per-particle element, else of an observable (a file of
        # scalar series only read back with no steps)
        main = "position" if "position" in elements else next((k for k in sorted(elements) if not k.startswith(_OBSERVABLE_PREFIX)), None)
        main = main if main is not None else next(iter(sorted(elements)), None)
        if main is not None:
            out["step"] = elements[main]["step"][:]
            out["time"] = elements[main]["time"][:]
        else:
            out["step"] = np.zeros(0, np.int64)
            out["time"] = np.zeros(0)
        for key, element in elements.items():
            if key == _BOX_EDGES:
                continue
            value = element["value"][()]
            if key.startswith(_OBSERVABLE_PREFIX):
                out["observables"][key[len(_OBSERVABLE_PREFIX) :]] = value
            else:
                out[key] = value
        box = f[f"particles/{group}/box"]
        out["box"] = {
            "dimension": int(box.attrs["dimension"]),
            "boundary": [_decode(b) for b in box.attrs["boundary"]],
            "edges": elements[_BOX_EDGES]["value"][()] if _BOX_EDGES in elements else None,
        }
        text = _read_parameters_json(f)
        out["parameters"] = json.loads(text) if text is not None else {}
        out["checkpoint_step"] = _checkpoint_step(f)
        return out
    finally:
        if close:
            f.close()


# --------------------------------------------------------------------------- XDMF


def _number_type(dtype: np.dtype) -> tuple[str, int] | None:
    """XDMF's NumberType and Precision, or None where XDMF has none (complex; float16: Float is 4 or 8 bytes)."""
    kind = {"f": "Float", "i": "Int", "u": "UInt", "b": "UChar"}.get(dtype.kind)
    if kind is None or (kind == "Float" and dtype.itemsize not in (4, 8)):
        return None
    if kind == "UInt" and dtype.itemsize == 1:
        kind = "UChar"
    if kind == "Int" and dtype.itemsize == 1:
        kind = "Char"
    return kind, dtype.itemsize


def _hyperslab(parent: ET.Element, source: str, shape: tuple[int, ...], dtype: np.dtype, start, count, dims: str) -> None:
    """A DataItem selecting ``count`` values from ``start`` of the HDF5 dataset ``source``."""
    slab = ET.SubElement(parent, "DataItem", ItemType="HyperSlab", Type="HyperSlab", Dimensions=dims)
    rank = len(shape)
    select = ET.SubElement(slab, "DataItem", Dimensions=f"3 {rank}", Format="XML", NumberType="Int")
    select.text = " ".join(str(v) for v in (*start, *([1] * rank), *count))
    kind, precision = _number_type(dtype)  # described dtypes only (write_xdmf leaves the others out)
    data = ET.SubElement(
        slab, "DataItem", Dimensions=" ".join(str(d) for d in shape), NumberType=kind, Precision=str(precision), Format="HDF"
    )
    data.text = source


def write_xdmf(h5_path: str | os.PathLike, xdmf_path: str | os.PathLike | None = None, group: str = "all") -> str:
    """Write an XDMF sidecar so ParaView/VisIt open the particles; returns its path.

    One Polyvertex grid per frame in a temporal collection; every per-particle
    element becomes a node attribute (scalar, vector, tensor, or one scalar per
    component otherwise, e.g. ``velocity_x``/``velocity_y`` in 2D) and scalar
    observables become grid attributes.  Data stay in the HDF5 file (hyperslabs).
    Elements of a dtype XDMF has no number type for (complex, float16) are left out
    of the sidecar (they stay in the HDF5 file); float16 positions are refused.
    """
    h5_path = os.fspath(h5_path)
    if xdmf_path is None:
        xdmf_path = os.path.splitext(h5_path)[0] + ".xdmf"
    xdmf_path = os.fspath(xdmf_path)
    href = os.path.relpath(os.path.abspath(h5_path), os.path.dirname(os.path.abspath(xdmf_path)))
    f, close = _open_for_reading(h5_path)
    try:
        elements = _elements(f, group)
        if "position" not in elements:
            raise ParameterError(f"{h5_path} has no /particles/{group}/position: nothing for XDMF to place")
        position = elements["position"]["value"]
        n_frames, n_particles = position.shape[0], position.shape[1]
        dim = position.shape[2] if position.ndim == 3 else 1
        if dim not in (2, 3):
            raise ParameterError(f"XDMF geometry needs 2D or 3D positions; got per-frame shape {position.shape[1:]}")
        if _number_type(position.dtype) is None:
            raise ParameterError(f"XDMF cannot describe positions of dtype {position.dtype} (its floats are 4 or 8 bytes); "
                                 "save positions as float32 or float64")
        times = elements["position"]["time"][:]
        fields = []  # (name, attribute type, center, dataset path, shape, dtype, component or None)
        for key, element in sorted(elements.items()):
            if key in ("position", _BOX_EDGES):
                continue
            value = element["value"]
            if value.shape[0] != n_frames or _number_type(value.dtype) is None:
                continue
            ds_path = value.name
            per = value.shape[1:]
            if key.startswith(_OBSERVABLE_PREFIX):
                if per == ():
                    fields.append((key[len(_OBSERVABLE_PREFIX) :], "Scalar", "Grid", ds_path, value.shape, value.dtype, None))
                continue
            if per[0] != n_particles:
                continue
            if per == (n_particles,):
                fields.append((key, "Scalar", "Node", ds_path, value.shape, value.dtype, None))
            elif per == (n_particles, 3):
                fields.append((key, "Vector", "Node", ds_path, value.shape, value.dtype, None))
            elif per == (n_particles, 3, 3):
                fields.append((key, "Tensor", "Node", ds_path, value.shape, value.dtype, None))
            elif len(per) == 2 and per[1] <= 9:
                names = "xyz" if per[1] <= 3 else [str(c) for c in range(per[1])]
                for c in range(per[1]):
                    fields.append((f"{key}_{names[c]}", "Scalar", "Node", ds_path, value.shape, value.dtype, c))
        root = ET.Element("Xdmf", Version="2.0")
        domain = ET.SubElement(root, "Domain")
        series = ET.SubElement(domain, "Grid", Name=group, GridType="Collection", CollectionType="Temporal")
        for i in range(n_frames):
            grid = ET.SubElement(series, "Grid", Name=f"frame_{i}", GridType="Uniform")
            ET.SubElement(grid, "Time", Value=repr(float(times[i])))
            ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n_particles), NodesPerElement="1")
            geometry = ET.SubElement(grid, "Geometry", GeometryType="XYZ" if dim == 3 else "XY")
            _hyperslab(
                geometry, f"{href}:{position.name}", position.shape, position.dtype,
                (i, 0, 0), (1, n_particles, dim), f"{n_particles} {dim}",
            )
            for name, kind, center, ds_path, shape, dtype, component in fields:
                attribute = ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center=center)
                rank = len(shape)
                if center == "Grid":
                    _hyperslab(attribute, f"{href}:{ds_path}", shape, dtype, (i,), (1,), "1")
                elif component is not None:
                    _hyperslab(attribute, f"{href}:{ds_path}", shape, dtype, (i, 0, component), (1, n_particles, 1), f"{n_particles}")
                else:
                    per = shape[1:]
                    dims = " ".join(str(d) for d in (n_particles, int(np.prod(per[1:], dtype=np.int64)))) if rank > 2 else f"{n_particles}"
                    _hyperslab(attribute, f"{href}:{ds_path}", shape, dtype, (i, *([0] * (rank - 1))), (1, *per), dims)
        ET.indent(root)
        text = '<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n' + ET.tostring(root, encoding="unicode") + "\n"
    finally:
        if close:
            f.close()
    tmp = xdmf_path + ".tmp"
    with open(tmp, "w") as out:
        out.write(text)
    os.replace(tmp, xdmf_path)
    return xdmf_path
