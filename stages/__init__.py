"""Pipeline stages: plain Python classes (construct, setup(), __call__(batch) -> batch). No Ray here."""
