from mast3r_sfm_dpp.cli import entry

raise SystemExit(entry())
