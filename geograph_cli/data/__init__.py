"""Datasets in: readers for Pasadena VOC, COCO and plain geotagged folders, the prepared index."""
