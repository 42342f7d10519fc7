"""Auditing a run: a static HTML report (summary tables, per-record overlays, prompts and reasons)."""

from tools.audit.report import build_report

__all__ = ["build_report"]
