"""Manifest builders: dataset roots and files -> one Parquet row per work item."""
