"""Affordance grounding: which object can do the task, and which part of it. The only LLM user."""
