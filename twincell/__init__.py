"""twincell: record-and-replay platform for an adaptive robot motion-planning cell."""

__version__ = "0.1.0"
