"""Doppelgangers++ classifier heads and the pair-score vote rules."""
