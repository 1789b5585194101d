"""Geotags: geodesy (WGS84, ENU), Sim(3) RANSAC, geotag files and EXIF, geotag-based evaluation of a
reconstruction (paper §3.3) and pair mining from GPS / heading (paper §3.1)."""
