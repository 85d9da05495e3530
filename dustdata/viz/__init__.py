"""Views of datasets and rollouts. The modules import their viewers' packages only when called."""
from __future__ import annotations


class RecordingError(ValueError):
    """A recording cannot be written: one line naming the file, the folder or the option."""
