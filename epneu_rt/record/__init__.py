"""Recording: the cycle message's fields (``fields``), the loop-side :class:`Recorder`
(``recorder``) with its shared-memory ring (``ring``; the loop's end: ``producer``) and its pipe
frames to the writer (``frames``), the binary cycle encoding (``cdr``), the MCAP file writer
(``mcapfile``), the writer process (``writer``), the reader (``reader``), the rotated files'
names (``naming``) and JSON-safe data (``jsondata``)."""
from .jsondata import jsonable
from .naming import rotated_name
from .reader import CycleLog, CycleStream, open_cycles, read_cycles
from .recorder import Recorder, RecordingError
from .writer import cycle_schema

__all__ = ["Recorder", "RecordingError", "read_cycles", "open_cycles", "CycleStream", "CycleLog", "rotated_name",
           "cycle_schema", "jsonable"]
