"""Doppelgangers++ classifier tooling: scoring pair lists (``scoring``), training the heads (``train``),
their datasets (``datasets``), the paper's metrics (``metrics``) and evaluation (``evaluate``)."""
