"""Object detection: the detector backends and the detect stage."""
