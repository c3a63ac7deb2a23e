"""``python -m epneu_rt.calibrate``: epneu-calibrate."""
import sys

from .cli import main

sys.exit(main())
