"""The plain design, its warm retune and the packet profile's design, side by side with a
previous tree (docs/tuning.md, section 12, "The noise-aware design's speed").

    git archive 81c85f4 src | tar -x -C /tmp/main81        # the previous tree's packages
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/speed_noise_design.py /tmp/main81 7

Each figure is measured in a fresh process (after one untimed design), the two trees
alternating round by round; prints the medians and [min, max] of wall and CPU time.  The
previous tree runs only the plain design and the retune (it has no profile).
"""
import json, os, statistics, subprocess, sys
PREVIOUS = sys.argv[1] if len(sys.argv) > 1 else "/tmp/main81"
ROUNDS = int(sys.argv[2]) if len(sys.argv) > 2 else 7
PY = sys.executable
MAIN = ":".join(f"{PREVIOUS}/src/{p}" for p in ("aqm_common", "aqm_plant", "aqm_pid_controller", "aqm_tuner", "aqm_bringup"))
CODE = r'''
import time, json
from aqm_tuner.design import design
kw = dict(sample_period=0.01, derivative_filter_tc=0.05)
design(50, 300, 0.2, 100, **kw)          # imports and caches warm
out = {}
t, c = time.perf_counter(), time.process_time(); r = design(50, 300, 0.2, 100, **kw)
out["design"] = (time.perf_counter() - t, time.process_time() - c, r.psi)
t, c = time.perf_counter(), time.process_time(); w = design(52, 300, 0.2, 100, **kw, previous=r.to_dict())
out["retune"] = (time.perf_counter() - t, time.process_time() - c, w.psi)
EXTRA
print(json.dumps(out))
'''
EXTRA_NEW = r'''
from aqm_tuner.linear_model import loop_model
pl = loop_model(50, 300, 0.2, 100, sample_period=0.01, derivative_filter_tc=0.05, gain_factor=1.34)
t, c = time.perf_counter(), time.process_time(); p = design(plant=pl, noise_rms=8.2, derivative_filter_range=(0.01, 1.0))
out["profile"] = (time.perf_counter() - t, time.process_time() - c, p.cost)
pl2 = loop_model(52, 300, 0.2, 100, sample_period=0.01, derivative_filter_tc=0.05, gain_factor=1.34)
t, c = time.perf_counter(), time.process_time(); q = design(plant=pl2, noise_rms=8.2, derivative_filter_range=(0.01, 1.0), previous=p.to_dict())
out["profile_retune"] = (time.perf_counter() - t, time.process_time() - c, q.cost)
'''
res = {"main": [], "this": []}
env0 = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
for k in range(ROUNDS):
    for tree in (("main", "this") if k % 2 == 0 else ("this", "main")):
        env = dict(env0)
        code = CODE.replace("EXTRA", EXTRA_NEW if tree == "this" else "")
        if tree == "main":
            env["PYTHONPATH"] = MAIN
        p = subprocess.run([PY, "-c", code], capture_output=True, text=True, env=env, cwd="/")
        res[tree].append(json.loads(p.stdout.strip().splitlines()[-1]))
for tree, rs in res.items():
    for key in rs[0]:
        wall = [r[key][0] for r in rs]; cpu = [r[key][1] for r in rs]
        print(f"{tree:5s} {key:15s} wall median {statistics.median(wall):.3f} s [{min(wall):.3f}, {max(wall):.3f}]  "
              f"cpu median {statistics.median(cpu):.3f} s [{min(cpu):.3f}, {max(cpu):.3f}]  value {rs[0][key][2]:.10f}")
