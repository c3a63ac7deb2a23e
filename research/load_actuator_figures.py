"""The twin's perturbation actuator alone (plant.load_actuator pid_cylinder defaults): how far its force
misses F_ext,ref = 500 sin 0.5t, carriage still and following 0.04 sin t; its step response and loop
figures. Quoted in docs/load_actuator.md. Usage: .venv/bin/python research/load_actuator_figures.py"""
import math
from epneu_rt import config
from epneu_rt.sim.load import PidCylinderLoad
sec = config.defaults()["plant"]["load_actuator"]
T = 1e-3
def run(vamp, n=20000):
    pid = PidCylinderLoad(sec, 4); errs = []; peak = 0
    for k in range(n):
        ref = 500.0 * math.sin(0.5 * k * T)
        f = pid.step(T, ref, vamp * math.cos(k * T))
        if k > 4000: errs.append(f - 500.0 * math.sin(0.5 * (k + 1) * T))
    return math.sqrt(sum(e*e for e in errs)/len(errs)), max(abs(e) for e in errs)
print("carriage still: rms %.2f N max %.2f N" % run(0.0))
print("carriage 0.04 sin t: rms %.2f N max %.2f N" % run(0.04))
# step response 0 -> 200 N: 63 % rise time
pid = PidCylinderLoad(sec, 4); t63 = None; mx = 0
for k in range(2000):
    f = pid.step(T, 200.0, 0.0); mx = max(mx, f)
    if t63 is None and f >= 0.632*200: t63 = (k+1)*T
print("step 200 N: 63%% at %.1f ms, overshoot %.1f %%" % (t63*1e3, (mx/200-1)*100))
# bandwidth: crossover kp*gain
print("crossover kp*gain = %.1f rad/s (%.2f Hz), PI zero ki/kp = %.1f rad/s" % (sec["kp"]*sec["force_per_volt_s"], sec["kp"]*sec["force_per_volt_s"]/2/math.pi, sec["ki"]/sec["kp"]))
