"""The audit of recordings: cycles assembled from the messages, each re-solved and judged.

It reads files through `cellctl.record` (the file format) and never the other way round:
the recorder knows nothing of audits. See docs/audits.md for the verdicts.
"""
