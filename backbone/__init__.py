"""The MASt3R network (ViT-L encoder, two cross-attending decoders, DPT + local-feature heads).

Nothing in here knows about SfM; see :mod:`mast3r_sfm_dpp` for the pipeline.
"""
