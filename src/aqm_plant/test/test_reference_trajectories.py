"""Recorded trajectories: the models' results bit for bit, as they were recorded.

Each case drives a :class:`PlantSimulator` with a deterministic law and compares the
SHA-256 of every telemetry column (float64 bytes) with the digest recorded when the
case was added.  A change of the arithmetic (an optimisation that reorders a sum, a
new clamp) shows here first; if such a change is right, it is explained in
CHANGELOG.md and docs/plant.md and the digests are recorded again with
``python src/aqm_plant/test/test_reference_trajectories.py``.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from aqm_plant.simulator import PlantSimulator


def kinked_law(k: int, q: float, q_ref: float = 80.0) -> float:
    """A deterministic law with a kink and a wobble, so that every sample matters.

    (The wobble is exact integer arithmetic, not ``math.sin``, whose last bit may
    differ between C libraries.)"""
    wobble = ((k * 7919) % 101 - 50) / 1000.0
    return min(1.0, max(0.0, 0.002 * (q - q_ref) + wobble))


def small_queue_law(k: int, q: float) -> float:
    return kinked_law(k, q, q_ref=10.0)


def red_coded_law(k: int, q: float) -> tuple[float, float]:
    """:func:`kinked_law` with RED's marking codes: below (1) at p = 0, count (2) or wait (3)."""
    p = kinked_law(k, q)
    return p, (1.0 if p == 0.0 else (2.0 if (k // 200) % 2 == 0 else 3.0))


#: name -> (plant values, samples, law or None (p held at p_init))
CASES = {
    "fluid_seed_plant": (dict(q_init=20.0), 3000, kinked_law),
    "fluid_tail_drop": (dict(p_init=0.0, buffer=200.0), 4000, None),
    "fluid_robustness": (dict(scenario="paper_robustness", seed=11), 3000, kinked_law),
    "fluid_steps_history_grows": (dict(scenario="steps", step_C_times=[5.0, 12.0],
                                       step_C_values=[120.0, 400.0], step_Tp_times=[8.0],
                                       step_Tp_values=[1.5], step_N_times=[15.0],
                                       step_N_values=[70.0]), 2500, kinked_law),
    "fluid_R_below_dt": (dict(N=3.0, C=2000.0, Tp=0.0, dt=0.004, sample_period=0.02,
                              buffer=50.0), 1500, small_queue_law),
    # the plain per-flow model (its TCP behaviours off: recorded before they existed)
    "flows_seed_plant": (dict(model="flows", seed=3, Tp_spread=0.1, flows_whole_packets=False,
                              flows_red_spacing=False), 1500, kinked_law),
    # the per-flow model as configured by default, and with every behaviour on (RED's codes)
    "flows_defaults": (dict(model="flows", seed=3, Tp_spread=0.1), 1500, red_coded_law),
    "flows_all_behaviours": (dict(model="flows", seed=3, flows_once_per_rtt=True, flows_timeouts=True,
                                  packet_drop_above=0.02), 1500, red_coded_law),
}

#: the digests recorded for each case (see the module docstring)
RECORDED = {
    'flows_all_behaviours': {
        't': '194f60bfc9eee93e',
        'q': '7af48fcaa480ceae',
        'W': 'e3c21d3fbf50ef62',
        'R': '01f535011b0e7441',
        'p': '76898d2ae7ae0776',
        'p_applied': '14bee19b895a5cad',
        'throughput': '94217544ea509bb7',
        'utilisation': '8a167ef3ce9f9dad',
        'arrival_rate': 'ef35d19108af3b76',
        'drops': '4dd27998d000b751',
        'N': '9c072761e53bffff',
        'C': '4226564ecc23c72a',
        'Tp': 'bfdb2ff6003bb3cd',
        'invalid_p': 'ff6698a6e831ffcf',
        'p_clamped': 'ff6698a6e831ffcf',
        'p_ignored': 'ff6698a6e831ffcf',
        'marking': 'e087e6635c2d523c',
        'marking_ignored': 'ff6698a6e831ffcf',
        'head_sojourn': '21a91f70232a2756',
        'served': '7b54222644cfbc8f',
        'q_mean': '8fea900b506d492b',
        'arrivals': '3e696ed26ac7ba82',
        'busy_time': '4ea0de502c819342',
        'flows_seen': '9237f7f7b385a16c',
        'rtt_samples': 'e2f7825c12bb9f36',
        'rtt_sum': '185c87f3c777dffe',
        'marks': 'c877b91473a9a824',
        'timeouts': 'fde529a3214fc779',
        'fast_recoveries': 'e665942e7469b49b',
        'early_drops': '4dd27998d000b751',
    },
    'flows_defaults': {
        't': '194f60bfc9eee93e',
        'q': 'e905523362a9eae1',
        'W': '7a8b80e747ccd642',
        'R': '995966fdf02a1920',
        'p': '751f581887284c37',
        'p_applied': 'fec9f1bc3e237a2a',
        'throughput': 'f2adc6f9eb0914dd',
        'utilisation': '2a163ff2c10a8a81',
        'arrival_rate': '41afa7f63cd03b7a',
        'drops': 'ff6698a6e831ffcf',
        'N': '9c072761e53bffff',
        'C': '4226564ecc23c72a',
        'Tp': 'bfdb2ff6003bb3cd',
        'invalid_p': 'ff6698a6e831ffcf',
        'p_clamped': 'ff6698a6e831ffcf',
        'p_ignored': 'ff6698a6e831ffcf',
        'marking': '97bd2b490c048a01',
        'marking_ignored': 'ff6698a6e831ffcf',
        'head_sojourn': 'fac4c4393edbf3c5',
        'served': '4964b0c584a93749',
        'q_mean': '6e48c91c98c7088f',
        'arrivals': '495c423552c4b8ef',
        'busy_time': 'bd5eb68c61aa596b',
        'flows_seen': '9c072761e53bffff',
        'rtt_samples': '28c0e56bc37ca353',
        'rtt_sum': 'ee823a727de559ba',
        'marks': 'c80524ccacfbfca2',
        'timeouts': 'ff6698a6e831ffcf',
        'fast_recoveries': 'ff6698a6e831ffcf',
        'early_drops': 'ff6698a6e831ffcf',
    },
    'flows_seed_plant': {
        't': '194f60bfc9eee93e',
        'q': '428213f92626f006',
        'W': 'e564b00dc0d5e67f',
        'R': 'fec30dce42fd9600',
        'p': '6d0db345d60d5d8e',
        'p_applied': 'f1ac74b3b13c53e5',
        'throughput': '834a19bd8d389dc8',
        'utilisation': '06e4ceb72260f121',
        'arrival_rate': '1a8778a129e6fbda',
        'drops': 'ff6698a6e831ffcf',
        'N': '9c072761e53bffff',
        'C': '4226564ecc23c72a',
        'Tp': 'bfdb2ff6003bb3cd',
        'invalid_p': 'ff6698a6e831ffcf',
        'p_clamped': 'ff6698a6e831ffcf',
        'p_ignored': 'ff6698a6e831ffcf',
        'marking': 'ff6698a6e831ffcf',
        'marking_ignored': 'ff6698a6e831ffcf',
        'head_sojourn': '0693aeda1524d9ce',
        'served': 'ca36269e2fbbaf4f',
        'q_mean': '731d4ea1686d257a',
        'arrivals': 'cba01334b2d5b5bf',
        'busy_time': 'c66210ead1b5264b',
        'flows_seen': '9c072761e53bffff',
        'rtt_samples': 'c63665c741a7d868',
        'rtt_sum': '036886590774b6ef',
        'marks': 'dce6549748b4d2e5',
    },
    'fluid_R_below_dt': {
        't': 'f99a6106e16590db',
        'q': 'bbf899dfdfddfe71',
        'W': '6aa8d2615fa14954',
        'R': '87b93dde2117c60e',
        'p': '098b18e428f533c8',
        'p_applied': '098b18e428f533c8',
        'throughput': 'e8d2ba3c1ef06657',
        'utilisation': 'b55e048e630dd877',
        'arrival_rate': 'a81c4d39ca48920f',
        'drops': 'ff6698a6e831ffcf',
        'N': '9b9dc6b8824e35b8',
        'C': '5a6ccd8f22b4b84f',
        'Tp': 'ff6698a6e831ffcf',
        'invalid_p': 'ff6698a6e831ffcf',
        'p_clamped': 'ff6698a6e831ffcf',
        'p_ignored': 'ff6698a6e831ffcf',
        'marking': 'ff6698a6e831ffcf',
        'marking_ignored': 'ff6698a6e831ffcf',
        'head_sojourn': '78f0690ad3a71a53',
        'served': 'a96fcf9a6ce0d64a',
        'q_mean': '23d4073d31ab1a00',
        'arrivals': '17ee3b8208570365',
        'busy_time': '9013013830c4e6c8',
        'flows_seen': '9b9dc6b8824e35b8',
        'rtt_samples': 'd414e860d3720d33',
        'rtt_sum': '9f81e8952de1ae21',
        'marks': '536097e8ced61eff',
    },
    'fluid_robustness': {
        't': 'c212ba6df5129c16',
        'q': '4b87cfbfc17dbba2',
        'W': 'c27feb3acd3f93d7',
        'R': 'dbcae1e3dc930bf1',
        'p': 'ccd012442687d31d',
        'p_applied': '2dfc3539541be949',
        'throughput': 'edf55cc5673ea767',
        'utilisation': 'f3bae132d8076f8d',
        'arrival_rate': '80b0fc0595caf435',
        'drops': '151ff79f29e96d21',
        'N': '0f1f4e4bbe91295c',
        'C': '4e1c1c2f53ae4795',
        'Tp': '51a03fa1a3954c75',
        'invalid_p': '151ff79f29e96d21',
        'p_clamped': '151ff79f29e96d21',
        'p_ignored': '151ff79f29e96d21',
        'marking': '151ff79f29e96d21',
        'marking_ignored': '151ff79f29e96d21',
        'head_sojourn': 'f7845d526d43c933',
        'served': '4e988e2e2d4a74c4',
        'q_mean': 'bffe7f893d3728cd',
        'arrivals': 'e18289d771a9fa0a',
        'busy_time': '4d85e2bf5ea45f0f',
        'flows_seen': '0f1f4e4bbe91295c',
        'rtt_samples': '5cde9c2884c2af92',
        'rtt_sum': '75670816d1b28156',
        'marks': 'fb434059949d2a86',
    },
    'fluid_seed_plant': {
        't': 'c212ba6df5129c16',
        'q': 'df2384a65f58a1b4',
        'W': '8205994ffcba0a38',
        'R': '16fe8371d70dbb5f',
        'p': '1f506d5074438484',
        'p_applied': 'bb4f1646ddba401f',
        'throughput': '1fe665fa22939ef3',
        'utilisation': '7678fb7947167a06',
        'arrival_rate': '9d3c134a35b6ddf0',
        'drops': '151ff79f29e96d21',
        'N': 'b2bdc66efff3ded7',
        'C': '7a70d0cc637c5ec0',
        'Tp': '663b7e2248a1e197',
        'invalid_p': '151ff79f29e96d21',
        'p_clamped': '151ff79f29e96d21',
        'p_ignored': '151ff79f29e96d21',
        'marking': '151ff79f29e96d21',
        'marking_ignored': '151ff79f29e96d21',
        'head_sojourn': '679c22087dc202f7',
        'served': '4ce89e0c7e23b5d9',
        'q_mean': '59aaf3356319d390',
        'arrivals': '6d58ca607ad84ae1',
        'busy_time': '077f2643ca2dd91d',
        'flows_seen': 'b2bdc66efff3ded7',
        'rtt_samples': '539dabde5b0d61b4',
        'rtt_sum': '96cb7ba6b0958020',
        'marks': 'f5e2f07c7125ed1d',
    },
    'fluid_steps_history_grows': {
        't': '4d4a0f6c8d142432',
        'q': '7cbf7b8ada8caed8',
        'W': '569ecfe7a487a851',
        'R': '3be143de0e1b54e3',
        'p': '52addcddc56e8bcd',
        'p_applied': 'b64ecde7c764d5cb',
        'throughput': '4dd41093337e5ba7',
        'utilisation': 'cb2099a74a4d91b3',
        'arrival_rate': 'bca41dd9c9c922bc',
        'drops': '28b4f41a7f3ee6d8',
        'N': 'd0412e87a5b415cc',
        'C': '3462270db542ed66',
        'Tp': '0c43937f2f1e4f2c',
        'invalid_p': '28b4f41a7f3ee6d8',
        'p_clamped': '28b4f41a7f3ee6d8',
        'p_ignored': '28b4f41a7f3ee6d8',
        'marking': '28b4f41a7f3ee6d8',
        'marking_ignored': '28b4f41a7f3ee6d8',
        'head_sojourn': '26ce6f8ccedc80aa',
        'served': '3b2df39b2762e5dc',
        'q_mean': '0b4e9083889ba998',
        'arrivals': 'fd01c730e6715e79',
        'busy_time': 'a10187a502924705',
        'flows_seen': 'd0412e87a5b415cc',
        'rtt_samples': 'a472c8534a897dd1',
        'rtt_sum': 'd8c5163ebb6d466c',
        'marks': 'e3f77b554d101e89',
    },
    'fluid_tail_drop': {
        't': '8e0d2bc1cf45e824',
        'q': 'ec851bd1c5605c51',
        'W': '035cb145cd4f68b9',
        'R': 'fdb9feba4a877320',
        'p': '0c92bddb4e96f3ea',
        'p_applied': '07e0a9ef0d026305',
        'throughput': 'dcfc9c58ddc16232',
        'utilisation': 'f1f0f94bcf5197ec',
        'arrival_rate': '96e8adf4a5db3d38',
        'drops': '42729b266b2a858d',
        'N': '7d559af71a67b601',
        'C': 'bd75bddaecc1a095',
        'Tp': '6677f36f7ac90d32',
        'invalid_p': '0c92bddb4e96f3ea',
        'p_clamped': '0c92bddb4e96f3ea',
        'p_ignored': '0c92bddb4e96f3ea',
        'marking': '0c92bddb4e96f3ea',
        'marking_ignored': '0c92bddb4e96f3ea',
        'head_sojourn': 'ad5410df95047056',
        'served': '77516892f168872d',
        'q_mean': '2bee6b5055c23e52',
        'arrivals': 'a5859070538bb267',
        'busy_time': 'd595140a9ee9ec27',
        'flows_seen': '7d559af71a67b601',
        'rtt_samples': '71ebb5f965867c88',
        'rtt_sum': 'e42f97b28f0c61bd',
        'marks': '0c92bddb4e96f3ea',
    },
}


def digest(values: dict, n: int, law) -> dict[str, str]:
    sim = PlantSimulator(values)
    rows = []
    for k in range(n):
        s = sim.sample()
        rows.append(s)
        if law is not None:
            answer = law(k, s["q"])
            sim.set_mark_probability(*(answer if isinstance(answer, tuple) else (answer,)))
        sim.advance()
    return {key: hashlib.sha256(np.array([r[key] for r in rows], dtype=np.float64).tobytes())
            .hexdigest()[:16] for key in rows[0]}


@pytest.mark.parametrize("name", sorted(CASES))
def test_trajectory_is_the_recorded_one(name):
    values, n, law = CASES[name]
    got = digest(values, n, law)
    assert got == RECORDED[name]


if __name__ == "__main__":  # print the digests to record
    for name in sorted(CASES):
        print(f"    {name!r}: {{")
        for key, h in digest(*CASES[name]).items():
            print(f"        {key!r}: {h!r},")
        print("    },")
