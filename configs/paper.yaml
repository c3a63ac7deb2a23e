# The paper's values as printed (Section IV): Q = I, k1 = 700, k2 = 1000, G = B^T,
# the law of eq. (14) without a tracking gain, Psi as printed (with the y_ref''' correction),
# exact states. With F_ext = 500 sin(0.5 t) this does NOT track (see docs/control.md);
# with `--set disturbance=[]` it converges at tF.
hal: {backend: sim}
controller:
  kind: ismc
  tf: 2.0
  q: [1.0, 1.0, 1.0]
  tracking_q: null
  psi_form: printed
  estimator: exact
  observer: {k1: 700.0, k2: 1000.0, G: [0.0, 0.0, 1.0], rho: 1000.0, discretisation: implicit}
reference: {kind: sine, amplitude: 0.04, omega: 1.0}
disturbance:
  - {kind: sine, amplitude: 500.0, omega: 0.5}
sensors: {ideal: true}
safety: {enabled: false}   # as printed it leaves the stroke; let the simulation show it
record: {path: runs/paper.mcap}
