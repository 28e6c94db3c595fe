"""The queue noise on the packet plant against the noise term's model (docs/tuning.md, section 6).

    scripts/isolated .venv/bin/python bench/noise_model.py

For the certified optimum of each case on the packet plant (seed 1, 60 s, t >= 20 s): the rms
of the 10 ms samples' jumps, their autocorrelation at lags 1, 2, 3, 5, 10, and the rms of the
PID's filtered derivative d (docs/controller.md) computed from the measured samples for several
filter time constants Tf, beside the two models' predictions: the jumps white and the noise
correlated over a round trip (the noise term's model, a = exp(-T/R0)), and the noise white on
the samples (a = 0).
"""

from __future__ import annotations

import math

import numpy as np


def main() -> int:
    from aqm_bringup.compare import CASES, _case_values, design_cell
    from aqm_bringup.loop_cells import plant_loop
    from aqm_bringup.stack_config import load_stack_config
    from aqm_common.interfaces import CONTROLLER_NODE, PLANT_NODE, TUNER_NODE
    from aqm_pid_controller.discretisation import derivative_response

    T = 0.01
    w = np.linspace(1e-5, math.pi / T, 400_001)
    for case, hold, R0 in (("example", None, 0.7), ("robustness", 0.1, 1.2), ("robustness", 5.0, 1.2)):
        v = _case_values(CASES[case], 60.0)
        ctl = design_cell({"entry": "optimum", "tuner": v[TUNER_NODE], "controller": v[CONTROLLER_NODE],
                           "plant": v[PLANT_NODE], "options": {}})["values"]
        plant = {**v[PLANT_NODE], "model": "packet", "seed": 1}
        if hold is not None:
            plant["robust_resample_period"] = hold
        cfg = load_stack_config(None, {PLANT_NODE: plant, CONTROLLER_NODE: {**v[CONTROLLER_NODE], **ctl},
                                       TUNER_NODE: v[TUNER_NODE]})
        tr = plant_loop(cfg.plant, cfg.controller)
        t, q = np.asarray(tr["t"]), np.asarray(tr["q"], float)
        q = q[t >= 20.0]
        e = np.diff(q)
        s = float(e.std())
        x = e - e.mean()
        acf = [float(np.dot(x[:-k], x[k:]) / np.dot(x, x)) for k in (1, 2, 3, 5, 10)]
        print(f"{case}, hold {hold}: rms of the jumps {s:.3f} packets, autocorrelation "
              + ", ".join(f"{a:.3f}" for a in acf))
        a = math.exp(-T / R0)
        for tf in (0.0, 0.01, 0.05, 0.15, 0.5, 1.0):
            d = np.zeros_like(q)
            for k in range(1, q.size):
                d[k] = (tf * d[k - 1] + (q[k] - q[k - 1])) / (tf + T)
            dd = np.abs(derivative_response(w, T, tf)) ** 2
            corr = s * math.sqrt(np.trapezoid(dd / np.abs(1 - a * np.exp(-1j * w * T)) ** 2, w) * T / math.pi)
            white = s / math.sqrt(2) * math.sqrt(np.trapezoid(dd, w) * T / math.pi)
            print(f"  Tf = {tf:g} s: rms of d measured {d[100:].std():.1f} packets/s, model {corr:.1f}, "
                  f"white samples {white:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
