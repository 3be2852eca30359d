"""The reference model that ships in the package: GeoGraph trained on synthetic streets.

``REFERENCE_MODEL`` is an fp16 checkpoint (optimiser state dropped) of a detector trained
alone and an association stage (GNN, edge head, geo net) on it, from a synthetic city of
320 panoramas at 1024x512, model input 512x256, one class ('tree'). It is what
``geograph demo`` maps with, and the model of last resort when ``map`` finds no trained
run. ``tools/reference_model.py`` rebuilds it from fixed seeds (README, "The reference
model").
"""

from __future__ import annotations

from pathlib import Path

# Absent from a build without it (model.runs then has no fallback).
REFERENCE_MODEL = Path(__file__).resolve().with_name("synth_trees.pt")
