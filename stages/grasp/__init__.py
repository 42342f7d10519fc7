"""Grasp proposals on part masks from depth, and the paper's top-down pick."""
