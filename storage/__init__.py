"""The bottom floor of the house: files on disk and the errors about them.

Nothing here imports Ray, stages or the pipeline, so reading a finished run (score, audit, export) needs
only this package and `schemas/`.

- `errors`: the error types every floor raises (per-item, usage, run-folder).
- `atomic`: the one atomic-write helper (temp file, fsync, rename, fsync of the folder).
- `run_folder`: the layout of a run's OUT folder and reading/writing its records and run.json.
- `datafiles`: reading an item's RGB, depth and label files with their checks.
"""
