"""Watching a cell: the live view served to Foxglove (`vfd run --view`, `vfd view`)."""
