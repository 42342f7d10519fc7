"""Test helpers shared by several test modules (tiny random models, ...)."""
