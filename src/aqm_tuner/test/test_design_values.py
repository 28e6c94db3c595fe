"""The design's optimum as main computed it before issue 19's speed work (7692ae1), to 1e-9.

The speed work (the band end's responses kept, the active-set QP's bookkeeping, no
masked-array checks in the unions) must not move an optimum: these values were printed
by ``design(...)`` of commit 7692ae1 (``bench/bench_design_speed.py`` compares the two
trees side by side), for the shipped digital configuration (T = 0.01 s, Tf = 0.05 s) and
its neighbours: the continuous PID, another filter, the noise-aware cost, another N.
"""

import pytest

from aqm_tuner.design import design

NET = dict(N=50.0, C=300.0, Tp=0.2, q0=100.0)

CASES = [
    ("continuous", {}, 2.6900270240533497, (1.565179009770867, 2.150897384644631, 1.127160490218921)),
    ("T=0.01 Tf=0.05 (shipped)", {"sample_period": 0.01, "derivative_filter_tc": 0.05}, 2.8038546956303123,
     (1.5140365032557042, 2.029865513648549, 1.0403423515974801)),
    ("T=0.01 Tf=0.02", {"sample_period": 0.01, "derivative_filter_tc": 0.02}, 2.7497630488920635,
     (1.537627776287273, 2.085767136735322, 1.0844858512610125)),
    ("T=0.01 Tf=0.05 noise 5", {"sample_period": 0.01, "derivative_filter_tc": 0.05, "noise_rms": 5.0},
     2.8585543079904787, (1.4694946437276275, 1.9812884106288071, 0.9127628026589057)),
    ("N=60 T=0.01 Tf=0.05", {"sample_period": 0.01, "derivative_filter_tc": 0.05, "N": 60.0},
     2.818768741390145, (1.5089840724731143, 1.8041344742017194, 0.9153676025523629)),
]


@pytest.mark.parametrize("name, kwargs, psi, r", CASES, ids=[c[0] for c in CASES])
def test_optimum_is_mains(name, kwargs, psi, r):
    res = design(**{**NET, **kwargs})
    assert res.psi == pytest.approx(psi, rel=0, abs=1e-9)
    assert (res.r.r0, res.r.r1, res.r.r2) == pytest.approx(r, rel=0, abs=1e-9)
    assert res.stable
