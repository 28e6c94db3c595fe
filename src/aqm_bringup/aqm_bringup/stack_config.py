"""The stack's configuration: one ROS parameter file for the three nodes (pure).

A file in ``config/`` has one ``ros__parameters`` section per node (``aqm_plant``,
``/**/aqm_plant`` for any namespace, ``aqm_pid_controller``, ``aqm_tuner``, ``/**``
for all of them: node names as rcl matches them); the same file is passed to
every node with ``--ros-args --params-file``, and ``aqm simulate`` / ``aqm run``
read it here with rcl's own value rules (:mod:`aqm_common.param_files`),
validated against the same parameter specs and cross-checks the nodes apply, so
a value a node would refuse is refused before anything starts.

Overrides from the command line have the form ``node.param=value``, the value
read as ``--ros-args -p param:=value`` reads it (``aqm_plant.N=45``,
``aqm_plant.duration=1e3``, ``aqm_tuner.w1_num=[0.01, 1.0]``).
"""

from __future__ import annotations

import importlib
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
from aqm_common.param_files import node_matches
from aqm_common.params import (ParameterError, ParamSpec, did_you_mean, load_params_file,
                               params_for_node, parse_value_text, validate, validate_all)

#: node -> (module, its ParamSpec list, its cross-parameter check or None); a check
#: either raises ParameterError or returns the reason a complete set is refused
NODE_SPECS = {
    PLANT_NODE: ("aqm_plant.params", "PLANT_PARAMS", "check_plant_values"),
    CONTROLLER_NODE: ("aqm_pid_controller.params", "SPECS", "check"),
    TUNER_NODE: ("aqm_tuner.params", "TUNER_PARAMS", "check"),
}
#: parameters every node accepts from rclpy itself
ROS_BUILTIN = ("use_sim_time",)
_ROS_SPECS = {"use_sim_time": ParamSpec("use_sim_time", False, "use the /clock topic as the node's clock")}

DEFAULT_CONFIG = "paper_example.yaml"


def specs_of(node: str):
    module, attr, _ = NODE_SPECS[node]
    return getattr(importlib.import_module(module), attr)


def cross_check(node: str, values: Mapping[str, Any]) -> None:
    """Apply the node's own cross-parameter rules; raise :class:`ParameterError`.

    A check that fails with an arithmetic or value error instead of refusing
    (e.g. a division by zero for an extreme value) is reported as a refusal with
    that error's text: a config is refused with a message, never a traceback.
    """
    module, _, attr = NODE_SPECS[node]
    if attr is None:
        return
    try:
        reason = getattr(importlib.import_module(module), attr)(values)
    except ParameterError:
        raise
    except (ValueError, ArithmeticError, MemoryError) as exc:
        reason = f"{node} refuses these values: {type(exc).__name__}: {exc}"
    if isinstance(reason, str) and reason:
        if node == TUNER_NODE and f"N = {values['N']!r}" not in reason:
            reason += (f" (the tuner's network N = {values['N']!r}, C = {values['C']!r}, "
                       f"Tp = {values['Tp']!r}, q0 = {values['q0']!r})")
        raise ParameterError(reason)


def config_dirs() -> list[Path]:
    """Where ``config/`` files are looked up: the source tree, then installed share dirs."""
    here = Path(__file__).resolve()
    dirs = [here.parents[3] / "config"]  # src/aqm_bringup/aqm_bringup/stack_config.py -> repo root
    for prefix in os.environ.get("AMENT_PREFIX_PATH", sys.prefix).split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / "share" / "aqm_bringup" / "config")
    return [d for d in dirs if d.is_dir()]


def find_config(name: str | os.PathLike) -> Path:
    """A config file by path, or a bare file name looked up in :func:`config_dirs`."""
    p = Path(name)
    if p.is_dir():
        raise ParameterError(f"config file {str(name)!r} is a directory, not a parameter file")
    if p.exists():
        return p
    if len(p.parts) == 1:
        for d in config_dirs():
            if (d / p.name).is_file():
                return d / p.name
    known = sorted({f.name for d in config_dirs() for f in d.glob("*.yaml")})
    raise ParameterError(f"config file {str(name)!r} not found (known: {', '.join(known) or 'none'})")


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"aqm_plant.N=45"`` -> ``("aqm_plant", "N", 45)``; the value read as ``-p N:=45`` is."""
    key, sep, raw = text.partition("=")
    node, dot, name = key.strip().partition(".")
    if not sep or not dot or not name or not node:
        raise ParameterError(f"override {text!r} must look like node.param=value, e.g. aqm_plant.N=45")
    if node not in NODE_SPECS:
        raise ParameterError(f"override {text!r}: unknown node {node!r}{did_you_mean(node, NODE_SPECS)} "
                             f"(one of {', '.join(NODE_SPECS)})")
    try:
        value = parse_value_text(raw)
    except ParameterError as exc:
        raise ParameterError(f"override {text!r}: the value {exc}") from None
    return node, name.strip(), value


def shown(text: str) -> str:
    """A command-line text as a message shows it: as typed, or quoted with escapes when it
    holds a newline or other unprintable character (a message is one line)."""
    return text if text.isprintable() else repr(text)


def _spec_table(node: str) -> dict[str, ParamSpec]:
    return {**{s.name: s for s in specs_of(node)}, **_ROS_SPECS}


def _overrides(overrides, path) -> dict[str, dict[str, Any]]:
    """Validated overrides per node; items are ``"node.param=value"`` or ``(origin, text)``."""
    if isinstance(overrides, Mapping):
        out = {}
        for node, vals in overrides.items():
            if node not in NODE_SPECS:
                raise ParameterError(f"override for unknown node {node!r}{did_you_mean(node, NODE_SPECS)}")
            out[node] = validate_all(list(_spec_table(node).values()), vals, f" (override {node}.*)")
        return out
    out: dict[str, dict[str, Any]] = {}
    errors = []
    for item in overrides:
        origin, text = item if isinstance(item, tuple) else (f"override {shown(item)}", item)
        try:
            node, name, value = parse_override(text)
            table = _spec_table(node)
            if name not in table:
                raise ParameterError(f"{node} has no parameter {name!r}{did_you_mean(name, table)}")
            out.setdefault(node, {})[name] = validate(table[name], value, ros_types=True)
        except ParameterError as exc:
            msg = str(exc)
            errors.append(msg if msg.startswith("override ") else f"{msg} ({origin})")
    if errors:
        raise ParameterError("; ".join(errors))
    return out


@dataclass
class StackConfig:
    """Validated parameters of the three nodes."""

    path: Path | None
    #: every parameter of every node (defaults, then the file, then overrides)
    values: dict[str, dict[str, Any]]
    #: what the command line set on top of the file, per node (passed on as ``-p``)
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: parameters for rclpy itself from the file (``use_sim_time``), per node
    ros: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: the nodes the file has no section for (they run on their built-in defaults)
    unconfigured: tuple[str, ...] = ()

    @property
    def plant(self) -> dict[str, Any]:
        return self.values[PLANT_NODE]

    @property
    def controller(self) -> dict[str, Any]:
        return self.values[CONTROLLER_NODE]

    @property
    def tuner(self) -> dict[str, Any]:
        return self.values[TUNER_NODE]


def load_stack_config(path: str | os.PathLike | None,
                      overrides: Iterable[str | tuple[str, str]] | Mapping[str, Mapping[str, Any]] = ()
                      ) -> StackConfig:
    """Read and validate a stack config; raise :class:`ParameterError` naming file, node and value.

    ``overrides``: ``"node.param=value"`` texts (or ``(origin, text)`` pairs, the
    origin naming the flag in messages) read with rcl's value rules, or a mapping
    ``{node: {param: value}}`` of Python values.  Every refusal is one
    :class:`ParameterError` listing every problem found.
    """
    files = load_params_file(str(path)) if path is not None else {}
    if path is not None and not files:
        raise ParameterError(f"config file {str(path)!r} holds no node section (a 'ros__parameters' "
                             "mapping under a node name): it is empty")
    fqns = ["/" + n for n in NODE_SPECS]
    unknown = [k for k in files if not any(node_matches(k, f) for f in fqns)]
    if unknown:
        raise ParameterError("; ".join(
            f"{path}: unknown node section {k!r}: it applies to none of {', '.join(fqns)}"
            f"{did_you_mean(k.rpartition('/')[2], NODE_SPECS)}" for k in unknown))
    extra = _overrides(overrides, path)
    values, ros = {}, {}
    errors = []
    unconfigured = []
    for node in NODE_SPECS:
        specs = specs_of(node)
        from_file = params_for_node(files, node)
        if path is not None and not from_file:
            unconfigured.append(node)
        builtin = {k: from_file.pop(k) for k in list(from_file) if k in ROS_BUILTIN}
        merged = {s.name: s.default for s in specs}
        try:
            where = f" (in {path} [{node}])"
            ros[node] = validate_all(list(_ROS_SPECS.values()), builtin, where, ros_types=True)
            merged.update(validate_all(specs, from_file, where, ros_types=True))
            merged.update({k: v for k, v in extra.get(node, {}).items() if k not in ROS_BUILTIN})
            ros[node].update({k: v for k, v in extra.get(node, {}).items() if k in ROS_BUILTIN})
        except ParameterError as exc:
            errors.append(str(exc))
        else:
            try:
                cross_check(node, merged)
            except ParameterError as exc:
                sources = " and ".join(x for x in (str(path) if path is not None else "",
                                                   "the command line" if extra.get(node) else "") if x)
                errors.append(f"{exc} [{node}" + (f", from {sources}]" if sources else "]"))
        values[node] = merged
    if errors:
        raise ParameterError("; ".join(errors))
    return StackConfig(Path(path) if path is not None else None, values, extra, ros, tuple(unconfigured))
