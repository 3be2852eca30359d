"""``geograph triangulate``: objects from bearing observations alone (no images)."""
