"""``geograph map``: the pipeline stages, one module each (input, detect, localize,
associate, merge, store, layers, viz) and the runner (run.map_run)."""
