"""Metrics: detection AP, re-identification mAP and edge F1, map precision/recall and
geo-localisation error."""
