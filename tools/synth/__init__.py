"""Synthetic data in public data-set layouts (UMD part-affordance) for tests and pipeline smoke runs.

`tools.synth.umd.synth_umd` is the entry point; `oval synth umd` is its command line.
"""
