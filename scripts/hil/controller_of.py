#!/usr/bin/env python3
"""Write the main job's controller and scenario (and, with ``--plant``, its plant) as overlays for the HIL.

scripts/hil-vcan's daemon runs configs/bench.yaml (the CAN link, the bench's safety) over the
twin's plant keys (configs/twin-overlay.yaml), with the controller of configs/sim.yaml, the main
job, merged in from here: whichever controller the main job ends up with, the HIL runs it over
CAN (issue 24's "Done when"). ``HIL_CONFIG`` names overlays merged over configs/sim.yaml first
(e.g. configs/twin-cascade.yaml, the force cascade), as `epneu-run --config configs/sim.yaml
--config FILE` would merge them.

OUT.yaml, the daemon's overlay: the merged ``controller`` section (kind, its cascade section,
compensation, model mass ...), the ``reference`` and the ``disturbance`` (the load's reference
when the daemon commands the load). The link, the loop and the safety stay the HIL's.

``--plant PLANT.yaml``, the emulator's world (and the daemon's arming prediction): the merged
``plant`` section whole (friction, valve, ``plant.load_actuator``: the load model the emulator
plays when the daemon commands the load), ``sensors``, ``sim.substeps`` and
``sim.delay_cycles``, so that the emulator plays what configs/sim.yaml simulates (say
``plant.load_actuator: pid_cylinder``) rather than configs/twin-overlay.yaml's copy of it.

    scripts/hil/controller_of.py OUT.yaml [--plant PLANT.yaml] [FILE ...]
Exit 2 with one line on a bad configuration (as epneu-run).
"""
from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

#: the daemon's overlay: what the main job's controller and scenario are
DAEMON_SECTIONS = ("controller", "reference", "disturbance")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    plant_out = None
    if "--plant" in argv:
        i = argv.index("--plant")
        if i + 1 >= len(argv):
            print("controller_of: --plant needs a file name", file=sys.stderr)
            return 2
        plant_out = argv[i + 1]
        del argv[i:i + 2]
    if not argv:
        print("usage: controller_of.py OUT.yaml [--plant PLANT.yaml] [FILE ...]", file=sys.stderr)
        return 2
    import yaml

    from epneu_rt import config as config_mod
    from epneu_rt.config.fields import as_dict
    from epneu_rt.errors import ConfigError

    out, files = argv[0], [os.path.join(ROOT, "configs", "sim.yaml")] + argv[1:]
    try:
        cfg = as_dict(config_mod.load(files, []))
    except ConfigError as exc:
        print(f"controller_of: {exc}", file=sys.stderr)
        return 2
    names = " + ".join(os.path.relpath(f, ROOT) for f in files)
    with open(out, "w", encoding="utf-8") as fh:
        fh.write(f"# the HIL daemon's controller and scenario: {', '.join(DAEMON_SECTIONS)} of {names}\n")
        yaml.safe_dump({k: cfg[k] for k in DAEMON_SECTIONS}, fh, sort_keys=False)
    section = cfg["controller"]
    print(f"controller_of: {out}: controller.kind {section['kind']} from {names}")
    if plant_out is not None:
        plant = {"plant": cfg["plant"], "sensors": cfg["sensors"],
                 "sim": {"substeps": cfg["sim"]["substeps"], "delay_cycles": cfg["sim"]["delay_cycles"]}}
        with open(plant_out, "w", encoding="utf-8") as fh:
            fh.write(f"# the HIL emulator's world: plant, sensors, sim.substeps/delay_cycles of {names}\n")
            yaml.safe_dump(plant, fh, sort_keys=False)
        print(f"controller_of: {plant_out}: plant.load_actuator.kind {cfg['plant']['load_actuator']['kind']} "
              f"from {names}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
