"""The network's four tuner parameters, N, C, Tp and q0 (their specs and ranges).

One definition for the tuner's parameter list (:data:`aqm_tuner.params.TUNER_PARAMS`
starts with them) and for the calibration file's checks (:mod:`aqm_tuner.calibration`
validates the networks a file names against them), so that neither of those modules
imports the other.
"""

from __future__ import annotations

from aqm_common.params import ParamSpec

from .linear_model import DOMAIN

#: the design domain, as every network parameter's description states it
DOMAIN_NOTE = " (design domain: R0 = q0/C + Tp in [%g, %g] s, W0 = R0 C/N <= %g packets)" % (
    DOMAIN.R0_min, DOMAIN.R0_max, DOMAIN.W0_max)

NETWORK_PARAMS = [
    ParamSpec("N", 50.0, "nominal number of TCP flows the design is for" + DOMAIN_NOTE, "flows",
              min=0.0, min_exclusive=True),
    ParamSpec("C", 300.0, "nominal link capacity" + DOMAIN_NOTE, "packets/s", min=0.0,
              min_exclusive=True),
    ParamSpec("Tp", 0.2, "nominal propagation delay" + DOMAIN_NOTE, "s", min=0.0),
    ParamSpec("q0", 100.0, "desired queue length (operating point; pushed as the controller's "
              "q_ref)" + DOMAIN_NOTE, "packets", min=0.0, min_exclusive=True),
]

#: which network a design from a calibration is for: the one the router measured (the
#: calibration file's ``network``) or the one the user told (here, not in
#: :mod:`aqm_tuner.calibration`, so that ``aqm design``'s parser does not import that)
NETWORK_CHOICES = ("measured", "told")
