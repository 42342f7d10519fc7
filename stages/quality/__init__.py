"""The quality stage: a score in [0, 1] and flags for every record, read from its masks (docs/quality.md)."""
