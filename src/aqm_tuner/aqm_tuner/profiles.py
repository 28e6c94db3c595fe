"""Named designs: which tuner values (and which controller set-up) a user should take.

A :class:`Profile` is a set of tuner parameter values (:data:`aqm_tuner.params.TUNER_PARAMS`
names) and the controller parameter values the design needs (:data:`aqm_pid_controller.params.SPECS`
names).  ``aqm design --profile NAME`` starts from them (explicit flags win); a parameter
file can set the same values for the nodes.  Pure Python.

``paper``
    The paper's method: the fluid plant, the paper's cost Psi, a fixed derivative filter.
    The certified optimum of docs/tuning.md; the default of the tuner node.
``packet``
    The design for real TCP (the packet-level plant, docs/tuning.md section 9): the plant's
    gain calibrated (``gain_factor``; until a calibration file gives the measured value,
    the mean of the three equilibria measured on the packet plant, docs/validation.md),
    the cost pricing the queue-sample noise (``noise_rms``, ``noise_weight``), the
    derivative filter chosen by the design in ``[derivative_filter_min,
    derivative_filter_max]``, the 10 ms digital loop, and the anti-windup judged on the
    PI part (``anti_windup``), which keeps the integral's action when the derivative's
    noise saturates p.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

__all__ = ["Profile", "PROFILES", "profile"]


@dataclass(frozen=True)
class Profile:
    """A named design.

    Attributes
    ----------
    name : str
    summary : str
        One line: what it is for.
    tuner : mapping
        Tuner parameter values (the rest keep their defaults).
    controller : mapping
        Controller parameter values the design needs (e.g. ``anti_windup``).
    """

    name: str
    summary: str
    tuner: Mapping[str, Any] = field(default_factory=dict)
    controller: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"name": self.name, "summary": self.summary, "tuner": dict(self.tuner),
                "controller": dict(self.controller)}


#: the gain factor K_real / K_fluid until a calibration gives it: the mean of the three
#: equilibria measured under the PID on the packet plant, p0 / p at q0 = 1.40 (40, 250, 0.3),
#: 1.25 (50, 300, 0.2) and 1.38 (60, 3750, 0.2) (docs/validation.md)
PACKET_GAIN_FACTOR = 1.34
#: the rms of the queue samples' jumps [packets, 10 ms samples] until a calibration gives it:
#: a constant network on the packet plant (0.89 on the paper's example; 8.2 in the robustness
#: scenario with its 0.1 s hold: docs/tuning.md, sections 6 and 9)
PACKET_NOISE_RMS = 0.89
#: the weight of the noise term (docs/tuning.md, section 9: chosen on the packet plant)
PACKET_NOISE_WEIGHT = 1.0
#: the range the design chooses the derivative filter in [s]
PACKET_FILTER_RANGE = (0.01, 1.0)
#: the anti-windup of the packet profile (docs/controller.md)
PACKET_ANTI_WINDUP = "conditional_integration_pi"

PROFILES: Mapping[str, Profile] = MappingProxyType({p.name: p for p in (
    Profile("paper", "the paper's method: fluid plant, the paper's cost Psi, fixed derivative "
                     "filter (the certified optimum)"),
    Profile("packet", "for real TCP: calibrated gain, noise-aware cost, the derivative filter "
                      "chosen by the design, anti-windup judged on the PI part",
            tuner=MappingProxyType({
                "sample_period": 0.01, "gain_factor": PACKET_GAIN_FACTOR, "extra_delay": 0.0,
                "noise_rms": PACKET_NOISE_RMS, "noise_weight": PACKET_NOISE_WEIGHT,
                "derivative_filter_min": PACKET_FILTER_RANGE[0],
                "derivative_filter_max": PACKET_FILTER_RANGE[1]}),
            controller=MappingProxyType({"anti_windup": PACKET_ANTI_WINDUP})),
)})


def profile(name: str) -> Profile:
    """The profile ``name``; ValueError naming the value and the profiles there are."""
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ValueError(f"profile = {name!r} is not allowed: must be one of "
                         + ", ".join(repr(p) for p in PROFILES)) from None
