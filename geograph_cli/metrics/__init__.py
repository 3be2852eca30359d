"""Evaluation metrics: detection mAP, re-identification mAP, geo-localisation error and map P/R/F1."""
