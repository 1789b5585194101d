#!/bin/sh
# Regenerate docs/viewer.png from the synthetic demo scene (two components, dropped doppelganger edges).
# Needs the viz extra (plotly), playwright and the system Chromium (apt-get install chromium); minutes on a CPU.
set -e
cd "$(dirname "$0")/.."
python -m mast3r_sfm_dpp view --demo out/demo --demo-align --screenshot docs/viewer.png "$@"
