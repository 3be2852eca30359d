"""A synthetic city with full ground truth: `geograph synth` as a library.

``generate_city(SynthConfig(...), out_dir)`` writes images rendered from true poses, their
annotations with noisy poses (Pasadena VOC layout for panoramas, COCO for dashcam frames),
the true object and camera positions (truth/*.csv) and the parameters (synth.json).
"""

from geograph_cli.synth.city import City, build_city
from geograph_cli.synth.config import DASHCAM, KINDS, PANORAMA, SynthConfig
from geograph_cli.synth.generate import SynthSummary, generate_city
from geograph_cli.synth.render import RenderedView, Renderer, ViewAnnotation

__all__ = [
    "DASHCAM",
    "KINDS",
    "PANORAMA",
    "City",
    "RenderedView",
    "Renderer",
    "SynthConfig",
    "SynthSummary",
    "ViewAnnotation",
    "build_city",
    "generate_city",
]
