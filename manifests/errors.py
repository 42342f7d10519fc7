"""Errors in building or reading a manifest: usage errors (exit code 2) that name the file and line."""


class ManifestError(ValueError):
    pass
