"""Grouping a scene's detections into objects from pairwise same-object scores (numpy only)."""
