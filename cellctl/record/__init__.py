"""Recording a cell run to MCAP, and reading, auditing and recovering recordings.

See docs/audits.md for the topics, the files and the guarantees.
"""

from cellctl.record.metadata import RunMetadata
from cellctl.record.writer import Recorder, RecorderHealth, RecorderState, RecorderStats

__all__ = ["Recorder", "RecorderHealth", "RecorderState", "RecorderStats", "RunMetadata"]
