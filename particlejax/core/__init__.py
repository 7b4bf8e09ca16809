"""Method-agnostic engine: pytrees, validation, precision, runner, neighbours, I/O, verification."""

from particlejax.core.pytree import pytree_dataclass, static_field, replace
from particlejax.core.validation import ParameterError, SimulationError, check_integer, check_range, check_positive
from particlejax.core.precision import precision, default_float

__all__ = [
    "pytree_dataclass",
    "static_field",
    "replace",
    "ParameterError",
    "SimulationError",
    "check_integer",
    "check_range",
    "check_positive",
    "precision",
    "default_float",
]
