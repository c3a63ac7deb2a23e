#!/usr/bin/env python3
"""The force cascade's signals around a reversal of the sine (docs/control.md, "The force
cascade"): configs/sim.yaml + configs/twin-cascade.yaml in simulated time, every 25th cycle
from 7.6 s: true error e, v_hat, P_d, P_hat, F_hat, u. Arguments: --set items (key=value)."""
import sys
import numpy as np
from epneu_rt.simulate import simulate
from epneu_rt import config
from epneu_rt.control.controller import build_controller
sets=sys.argv[1:]
cfg=config.load(["configs/sim.yaml","configs/twin-cascade.yaml"],sets,typed=False)
ctl=build_controller(cfg)
log=[]
orig=ctl.step
def step(t,m):
    u=orig(t,m); log.append((t,ctl.P_d,ctl.P_hat,ctl.F_hat,ctl.v_hat,u)); return u
ctl.step=step
r=simulate(cfg,9.0,controller=ctl)
t=r.col("t"); s=r.col("sigma_true")
L=np.array(log)
for i in range(7600,8200,25):
    print(f"{t[i]:.3f} e {s[i]*1e3:+.3f} v {L[i,4]*1e3:+7.2f}mm/s Pd {L[i,1]:8.1f} P {L[i,2]:8.1f} F {L[i,3]:8.1f} u {L[i,5]:+.3f}")
