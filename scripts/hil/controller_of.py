#!/usr/bin/env python3
"""Write the ``controller`` section of a configuration as an overlay for the HIL's daemon.

scripts/hil-vcan's daemon runs configs/bench.yaml (the CAN link, the bench's safety) over the
twin's plant keys (configs/twin-overlay.yaml), with the controller of configs/sim.yaml, the main
job, merged in from here: whichever controller the main job ends up with, the HIL runs it over
CAN (issue 24's "Done when"). ``HIL_CONFIG`` names overlays merged over configs/sim.yaml first
(e.g. configs/twin-cascade.yaml, the force cascade), as `epneu-run --config configs/sim.yaml
--config FILE` would merge them. Only the controller section is taken: the plant, sensors,
link and safety stay the HIL's.

    scripts/hil/controller_of.py OUT.yaml [FILE ...]
Exit 2 with one line on a bad configuration (as epneu-run).
"""
from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: controller_of.py OUT.yaml [FILE ...]", file=sys.stderr)
        return 2
    import yaml

    from epneu_rt import config as config_mod
    from epneu_rt.config.fields import as_dict
    from epneu_rt.errors import ConfigError

    out, files = argv[0], [os.path.join(ROOT, "configs", "sim.yaml")] + argv[1:]
    try:
        cfg = config_mod.load(files, [])
    except ConfigError as exc:
        print(f"controller_of: {exc}", file=sys.stderr)
        return 2
    section = as_dict(cfg["controller"])
    with open(out, "w", encoding="utf-8") as fh:
        fh.write(f"# the HIL daemon's controller: the controller section of {' + '.join(files)}\n")
        yaml.safe_dump({"controller": section}, fh, sort_keys=False)
    print(f"controller_of: {out}: controller.kind {section['kind']} from {' + '.join(os.path.relpath(f, ROOT) for f in files)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
