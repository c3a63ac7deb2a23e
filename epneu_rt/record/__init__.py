"""Recording: the cycle message's fields (``fields``), the shared-memory ring and the loop-side
:class:`Recorder` (``ring``), the MCAP writer process (``writer``) and the reader (``reader``)."""
from .reader import CycleLog, read_cycles
from .ring import Recorder, RecordingError, jsonable, rotated_name
from .writer import cycle_schema

__all__ = ["Recorder", "RecordingError", "read_cycles", "CycleLog", "rotated_name", "cycle_schema",
           "jsonable"]
