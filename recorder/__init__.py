"""The recorder role: MCAP record / replay / inspection of zenav runs.

- :class:`Recorder` (``zenav record``; :func:`run_recorder` is ``zenav up``'s child):
  ``zenav/<run>/**`` -> one MCAP file, raw msgpack channels plus Foxglove JSON channels;
  crash-safe chunking.
- :func:`replay` (``zenav replay``): republish a recording on Zenoh.
- :func:`load_transitions`: the TransitionBatch messages of a log (learner warm start).
- :class:`LogReader`: front-to-back reading tolerant of truncation and corruption.
- :func:`inspect_log` (``zenav inspect``) and :func:`plot` (``zenav plot``).

Command modules: ``deploy.commands.record``, ``replay``, ``inspect``, ``plot``.
"""

from recorder.inspection import Inspection, inspect_log
from recorder.reader import LogMessage, LogReader, ReadReport, load_transitions
from recorder.recorder import (
    RecordStats, Recorder, record_until_stopped, run_recorder,
)
from recorder.replay import ReplayReport, replay

__all__ = ["Inspection", "inspect_log", "LogMessage", "LogReader", "ReadReport",
           "load_transitions", "RecordStats", "Recorder",
           "record_until_stopped", "run_recorder",
           "ReplayReport", "replay"]
