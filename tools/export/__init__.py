"""Exporters of a run's records to other formats (COCO, GraspNet, Contact-GraspNet)."""
