"""The recording format: a cell run recorded to MCAP, read back (damaged or not), recovered.

The audit of recordings is cellctl.audit, on top of this package. See docs/audits.md for
the topics, the files and the guarantees.
"""

from cellctl.record.metadata import RunMetadata
from cellctl.record.writer import Recorder, RecorderHealth, RecorderState, RecorderStats

__all__ = ["Recorder", "RecorderHealth", "RecorderState", "RecorderStats", "RunMetadata"]
