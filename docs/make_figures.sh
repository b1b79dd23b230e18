#!/usr/bin/env bash
# Rebuild the README's figures in docs/: the demo's trajectory plot, a KITTI 06 stereo trajectory
# plot, and a screenshot of rerun's web viewer on the demo recording.
# Needs ../shared (KITTI 06 frames, tools/rerun_screenshot.js), Debian's chromium
# (apt-get install chromium) and playwright-core (npm install playwright-core@1.64.1 in a scratch
# folder, NODE_PATH=<that folder>/node_modules). The viewer must load for ~150 s on a 2-core CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
SHARED=${SEMSLAM_SHARED:-../shared}
TMP=$(mktemp -d)
.venv/bin/semslam demo --no-progress --rrd "$TMP/demo.rrd"
cp results/synthetic-loop/latest/trajectory.png docs/demo_trajectory.png
.venv/bin/semslam run kitti "$SHARED/data/kitti_odometry_06_f0000-0050_stereo" -s 06 -c configs/kitti_stereo.yaml --no-progress
cp results/kitti-06/latest/trajectory.png docs/kitti06_stereo_trajectory.png
.venv/bin/rerun --serve-web --bind 127.0.0.1 "$TMP/demo.rrd" &
viewer=$!
trap 'kill $viewer' EXIT
sleep 5
node "$SHARED/tools/rerun_screenshot.js" "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy" "$TMP/viewer.png" 150000
.venv/bin/python -c "import sys; from PIL import Image; Image.open(sys.argv[1]).convert('RGB').resize((1200, 750), Image.LANCZOS).save('docs/demo_viewer.jpg', quality=85, optimize=True)" "$TMP/viewer.png"
