from mast3r_sfm_dpp.cli import main

raise SystemExit(main())
