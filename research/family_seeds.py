#!/usr/bin/env python3
"""The sine on one family bench over sensor seeds 1-5, the controller's friction from
research/cascade_family.py's --json (its calibration of that bench): is a pass the bench's or
its noise's? Usage (from the worktree, its venv): research/family_seeds.py FILE.json BENCH ...
"""
import sys, json, subprocess, tempfile
sys.path.insert(0, 'research'); sys.path.insert(0, '.')
import cascade_family as cf
bl, ov = cf.benches(40)
a = json.load(open(sys.argv[1]))
for i in map(int, sys.argv[2:]):
    b = dict(bl[i][1]); out = []
    F_c, F_s = a['calibration'][str(i)]
    for seed in (1, 2, 3, 4, 5):
        b['sensors.seed'] = seed
        sets = [f"{k}={json.dumps(v)}" for k, v in ov.items()] + [f"controller.compensation.coulomb_friction={F_c}", f"controller.compensation.static_friction={F_s}"]
        with tempfile.TemporaryDirectory() as wd:
            r = cf.run((i, 'sine', b, [str(cf.ROOT / 'configs' / 'sim.yaml')], sets, wd))
        out.append(round(r[3]*1e3, 3))
    print(i, "sine sup mm over sensor seeds 1-5:", out, flush=True)
