"""``geograph view``: a map file -> one self-contained HTML page (viewing.page)."""
