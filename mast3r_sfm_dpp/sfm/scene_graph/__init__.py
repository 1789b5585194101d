"""Scene graphs: which pairs the pairwise stage runs (``graphs``: MASt3R's graph strings and pair files;
``retrieval``: global descriptors from the encoder tokens, optional ASMK)."""
