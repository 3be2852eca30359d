"""The model that ships in the package: GeoGraph for street trees, real photos and synthetic.

``REFERENCE_MODEL`` is an fp16 checkpoint (optimiser state dropped): a detector fine-tuned on
the labelled real photos of ``datasets/real`` (its train and val places) together with a
synthetic city, and an association stage (GNN, edge head, geo net) trained on the frozen
detector over the synthetic city; one class, 'tree'. ``REFERENCE_CARD`` beside it says what
it was trained on and what it scored on the real test places; ``reference_note()`` is the
line ``map`` and ``eval`` print when they fall back on it. ``tools/reference_model.py``
rebuilds both.
"""

from __future__ import annotations

import json
from pathlib import Path

# Absent from a build without it (model.runs then has no fallback).
REFERENCE_MODEL = Path(__file__).resolve().with_name("street_trees.pt")
REFERENCE_CARD = REFERENCE_MODEL.with_suffix(".json")


def reference_card(card: Path | None = None) -> dict:
    """The packaged model's card (what it learnt from, what it scored); {} without one."""
    try:
        loaded = json.loads((card or REFERENCE_CARD).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return loaded if isinstance(loaded, dict) else {}


def reference_note(card: Path | None = None) -> str:
    """One line: the packaged model is used, what it was trained on, what it scored."""
    info = reference_card(card)
    trained = info.get("trained_on", "synthetic streets")
    score = info.get("real_test_ap50")
    scored = (f"; tree AP@0.5 {score:.2f} on {info.get('real_test_images')} real test photos "
              f"of {info.get('real_test_places')}" if isinstance(score, int | float) else "")
    return (f"using the reference model (trained on {trained}{scored}); fine-tune it on your "
            "own photos: geograph train --stage detector --init-detector reference "
            "(docs/real-photos.md)")
