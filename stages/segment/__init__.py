"""Part segmentation: the segmenter backends and the segment stage."""
