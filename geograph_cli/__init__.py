"""GeoGraph: map urban objects from street-level imagery.

The package is a library first: ``geograph_cli.geometry``, ``.synth``, ``.data``,
``.model``, ``.engine``, ``.metrics`` and ``.export`` can be used without the CLI,
which lives in ``geograph_cli.cli`` and only parses, validates and calls them.
"""

__version__ = "0.1.0"
