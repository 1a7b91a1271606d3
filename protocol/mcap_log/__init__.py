"""MCAP record / replay / inspection of zenav runs (DESIGN.md: protocol's "MCAP record /
replay").

- :class:`Recorder` (``zenav record``; :func:`run_recorder` is ``zenav up``'s child):
  ``zenav/<run>/**`` -> one MCAP file, raw msgpack channels plus Foxglove JSON channels;
  crash-safe chunking.
- :func:`replay` (``zenav replay``): republish a recording on Zenoh.
- :func:`load_transitions`: the TransitionBatch messages of a log (learner warm start).
- :class:`LogReader`: front-to-back reading tolerant of truncation and corruption.
- :func:`inspect_log` (``zenav inspect``) and :func:`plot` (``zenav plot``).

Command modules: ``protocol.mcap_log.record_cli``, ``replay_cli``, ``inspect_cli``,
``plot_cli``.
"""

from protocol.mcap_log.inspection import Inspection, inspect_log
from protocol.mcap_log.reader import LogMessage, LogReader, ReadReport, load_transitions
from protocol.mcap_log.recorder import (
    RecordStats, Recorder, camera_key, camera_publisher, record_until_stopped, run_recorder,
)
from protocol.mcap_log.replay import ReplayReport, replay

__all__ = ["Inspection", "inspect_log", "LogMessage", "LogReader", "ReadReport",
           "load_transitions", "RecordStats", "Recorder", "camera_key", "camera_publisher",
           "record_until_stopped", "run_recorder",
           "ReplayReport", "replay"]
