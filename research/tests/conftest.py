"""research/tests: the research tools' own tests (`python -m pytest research/tests`)."""
import sys
from pathlib import Path

RESEARCH = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(RESEARCH))
