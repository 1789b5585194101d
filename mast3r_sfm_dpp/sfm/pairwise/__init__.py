"""Pairwise stage: batched inference, doppelganger scores, reciprocal-NN matching, artefact store."""
