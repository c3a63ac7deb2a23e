"""Recording: the cycle message's fields (``fields``), the shared-memory ring and the loop-side
:class:`Recorder` (``ring``), the binary cycle encoding (``cdr``), the MCAP file writer (``mcapfile``), the writer process
(``writer``) and the reader (``reader``)."""
from .reader import CycleLog, CycleStream, open_cycles, read_cycles
from .ring import Recorder, RecordingError, jsonable, rotated_name
from .writer import cycle_schema

__all__ = ["Recorder", "RecordingError", "read_cycles", "open_cycles", "CycleStream", "CycleLog", "rotated_name",
           "cycle_schema", "jsonable"]
