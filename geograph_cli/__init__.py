"""GeoGraph: map urban objects from street-level imagery.

The package is a library first: ``geograph_cli.geometry``, ``.clustering``, ``.synth``,
``.data``, ``.model``, ``.metrics``, ``.export``, ``.training``, ``.mapping``,
``.evaluation``, ``.bearings`` and ``.demo`` can be used without the CLI, which lives in
``geograph_cli.cli`` and only parses, validates, shows progress and calls them (docs/design.md,
"Code map").
"""

__version__ = "0.1.0"
