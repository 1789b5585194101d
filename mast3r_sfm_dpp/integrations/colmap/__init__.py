"""COLMAP (pycolmap) with the doppelganger filter: ``database`` (SQLite reading and filtered copies),
``stages`` (SIFT extraction, matching, mapping), ``convert`` (models as result types), ``run`` (the
``colmap`` and ``filter-db`` jobs)."""
