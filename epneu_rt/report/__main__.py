"""``python -m epneu_rt.report RUN.mcap``: as ``epneu-report``."""
import sys

from . import main

sys.exit(main())
