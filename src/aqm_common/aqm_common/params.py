"""Parameter specifications shared by the nodes, the CLI and the config loader.

Pure Python (no rclpy import): a node turns the same :class:`ParamSpec` table
into ROS parameter declarations with descriptors (see :mod:`aqm_common.ros`),
and ``aqm simulate`` validates a ROS parameter file against it, so a value that
a node would refuse is refused everywhere with the same message.

A spec names its unit and its allowed range; :func:`validate` returns the value
coerced to the spec's type or raises :class:`ParameterError` with a message
that names the parameter, the value and the allowed range, e.g.::

    N = 0.0 is out of range: must be > 0 (number of TCP flows)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

__all__ = [
    "ParamSpec",
    "ParameterError",
    "validate",
    "validate_all",
    "defaults",
    "resolve",
    "load_params_file",
    "params_for_node",
    "did_you_mean",
    "flatten",
    "unflatten",
    "ros_scalar",
    "parse_value_text",
]


class ParameterError(ValueError):
    """A parameter value (or a set of them) was refused; the message says why."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default, meaning, unit and allowed values.

    The type is the type of ``default``: ``float``, ``int``, ``bool``, ``str``
    or a list of floats (``default`` a tuple of floats).  Numeric bounds are
    inclusive unless ``min_exclusive``/``max_exclusive`` is set.  ``choices``
    restricts a string.  ``read_only`` parameters can only be set at start-up
    (command line or parameter file).
    """

    name: str
    default: Any
    description: str
    unit: str = ""
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    max_exclusive: bool = False
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    #: for float-array parameters: required length range (inclusive)
    min_length: int = 0
    max_length: int | None = None
    #: integers given for a float parameter are accepted (``ros2 param set N 40``)
    kind: str = field(init=False, default="")

    def __post_init__(self) -> None:
        d = self.default
        if isinstance(d, bool):
            kind = "bool"
        elif isinstance(d, int):
            kind = "int"
        elif isinstance(d, float):
            kind = "float"
        elif isinstance(d, str):
            kind = "str"
        elif isinstance(d, (tuple, list)):
            kind = "float_array"
            object.__setattr__(self, "default", tuple(float(x) for x in d))
        else:
            raise TypeError(f"unsupported default type for {self.name}: {type(d).__name__}")
        object.__setattr__(self, "kind", kind)
        # the default itself must be valid
        validate(self, self.default)

    def range_text(self) -> str:
        """Human description of the allowed values, e.g. ``> 0`` or ``in [0, 1]``."""
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return "a string"
        parts = []
        if self.min is not None and self.max is not None:
            lo = "(" if self.min_exclusive else "["
            hi = ")" if self.max_exclusive else "]"
            parts.append(f"in {lo}{_fmt(self.min, self.kind)}, {_fmt(self.max, self.kind)}{hi}")
        elif self.min is not None:
            parts.append(("> " if self.min_exclusive else ">= ") + _fmt(self.min, self.kind))
        elif self.max is not None:
            parts.append(("< " if self.max_exclusive else "<= ") + _fmt(self.max, self.kind))
        else:
            parts.append("finite")
        if self.kind == "float_array":
            n = (f"{self.min_length}..{self.max_length}" if self.max_length is not None
                 else f"at least {self.min_length}")
            return f"a list of {n} numbers, each " + parts[0]
        if self.kind == "int":
            return "an integer " + parts[0]
        return parts[0]

    def describe(self) -> str:
        """One line for a ROS parameter descriptor: meaning, unit, range."""
        unit = f" [{self.unit}]" if self.unit else ""
        return f"{self.description}{unit}; {self.range_text()}"


def _fmt(x: float, kind: str = "float") -> str:
    """A bound as text: integers exactly (a seed bound of 2**63 - 1 reads as such), else ``%g``."""
    if kind == "int" and float(x).is_integer():
        return str(int(x))
    return f"{x:g}"


def _check_number(spec: ParamSpec, x: float, label: str) -> None:
    what = f"{label} = {x!r}"
    if not math.isfinite(x):
        raise ParameterError(f"{what} is not finite: must be {spec.range_text()} ({spec.description})")
    lo_bad = spec.min is not None and (x <= spec.min if spec.min_exclusive else x < spec.min)
    hi_bad = spec.max is not None and (x >= spec.max if spec.max_exclusive else x > spec.max)
    if lo_bad or hi_bad:
        raise ParameterError(f"{what} is out of range: must be {spec.range_text()} ({spec.description})")


def validate(spec: ParamSpec, value: Any, *, ros_types: bool = False) -> Any:
    """Return ``value`` coerced to the spec's type, or raise :class:`ParameterError`.

    ``ros_types``: also refuse what a node's declaration refuses for a value read
    from a parameter file or ``-p`` (:mod:`aqm_common.param_files`): a double for an
    integer parameter (``seed: 3.0``; rclpy: "expecting type 'INTEGER'") and the
    untyped empty list.  Integers for double parameters are accepted everywhere
    (the nodes declare them with dynamic typing).
    """
    name = spec.name
    kind = spec.kind
    if ros_types:
        if value is None:
            raise ParameterError(f"{name} = [] is an empty list, which has no type in a ROS parameter "
                                 f"file: leave {name} out for its default, or give "
                                 f"{spec.range_text()}")
        if kind == "int" and isinstance(value, float):
            raise ParameterError(f"{name} = {value!r} is a double: ROS gives an integer parameter "
                                 f"only an integer (without a dot or exponent); must be "
                                 f"{spec.range_text()}")
    if kind == "bool":
        if isinstance(value, bool):
            return value
        raise ParameterError(f"{name} = {value!r} has the wrong type: must be true or false")
    if kind == "str":
        if not isinstance(value, str):
            raise ParameterError(f"{name} = {value!r} has the wrong type: must be {spec.range_text()}")
        if spec.choices is not None and value not in spec.choices:
            raise ParameterError(f"{name} = {value!r} is not allowed: must be {spec.range_text()}")
        return value
    if kind in ("float", "int"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(
                f"{name} = {value!r} has the wrong type: must be a number {spec.range_text()}")
        if kind == "int":
            if isinstance(value, float):
                if not (math.isfinite(value) and value.is_integer()):
                    raise ParameterError(f"{name} = {value!r} is not an integer: must be {spec.range_text()}")
                value = int(value)
            _check_number(spec, value, name)
            return int(value)
        value = float(value)
        _check_number(spec, value, name)
        return value
    # float array
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ParameterError(f"{name} = {value!r} has the wrong type: must be {spec.range_text()}")
    out = []
    for i, x in enumerate(value):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ParameterError(f"{name}[{i}] = {x!r} has the wrong type: must be a number")
        _check_number(spec, float(x), f"{name}[{i}]")
        out.append(float(x))
    n = len(out)
    if n < spec.min_length or (spec.max_length is not None and n > spec.max_length):
        raise ParameterError(f"{name} = {list(value)!r} has {n} entries: must be {spec.range_text()}")
    return tuple(out)


def _table(specs: Iterable[ParamSpec]) -> dict[str, ParamSpec]:
    return {s.name: s for s in specs}


def defaults(specs: Iterable[ParamSpec]) -> dict[str, Any]:
    """The default value of every parameter, by name."""
    return {s.name: s.default for s in specs}


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``known`` to a misspelt ``name``, else ``""``.

    A name that differs only in case comes first (``n`` -> ``N``: difflib alone finds
    nothing for a one-letter name), then difflib's closest match, also ignoring case.
    """
    known = list(known)
    same = [k for k in known if k.lower() == name.lower()]
    if same:
        return f" (did you mean {same[0]!r}?)"
    import difflib                     # here: only a refusal needs it (start-up of `aqm design`)

    close = difflib.get_close_matches(name, known, n=1)
    if not close:
        lower = {k.lower(): k for k in known}
        close = [lower[c] for c in difflib.get_close_matches(name.lower(), list(lower), n=1)]
    return f" (did you mean {close[0]!r}?)" if close else ""


def _unknown(name: str, known: Iterable[str], where: str) -> ParameterError:
    return ParameterError(f"unknown parameter {name!r}{where}{did_you_mean(name, known)}")


def validate_all(specs: Iterable[ParamSpec], values: Mapping[str, Any], where: str = "", *,
                 ros_types: bool = False) -> dict[str, Any]:
    """Validate every entry of ``values`` (all must be known); return the coerced dict.

    All problems are collected and reported together in one :class:`ParameterError`;
    ``ros_types`` as in :func:`validate`.
    """
    table = _table(specs)
    out: dict[str, Any] = {}
    errors = []
    for name, value in values.items():
        spec = table.get(name)
        if spec is None:
            errors.append(str(_unknown(name, table, where)))
            continue
        try:
            out[name] = validate(spec, value, ros_types=ros_types)
        except ParameterError as exc:
            errors.append(str(exc) + where)
    if errors:
        raise ParameterError("; ".join(errors))
    return out


def resolve(specs: Iterable[ParamSpec], overrides: Mapping[str, Any] | None = None,
            where: str = "", ignore: Iterable[str] = ("use_sim_time",)) -> dict[str, Any]:
    """Defaults updated with validated ``overrides`` (names in ``ignore`` are skipped)."""
    specs = list(specs)
    values = defaults(specs)
    if overrides:
        skip = set(ignore)
        values.update(validate_all(specs, {k: v for k, v in overrides.items() if k not in skip}, where))
    return values


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested parameter mappings to dotted names, as ROS does: ``{"pie": {"target": 1}}``
    -> ``{"pie.target": 1}``.  Values (lists included) are kept as they are."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """The inverse of :func:`flatten`: dotted names back to nested mappings."""
    out: dict[str, Any] = {}
    for key, value in flat.items():
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


# the ROS parameter-file rules live in their own module; these names stay importable here
from .param_files import load_params_file, params_for_node, parse_value_text, ros_scalar  # noqa: E402
