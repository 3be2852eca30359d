"""``geograph demo``: the whole pipeline on a small synthetic city, through the library."""
