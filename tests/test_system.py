"""Layering: the geometric core never pulls in torch, rerun or open3d."""

import subprocess
import sys


def test_slam_system_does_not_import_heavy_libraries():
    code = (
        "import sys, slam.system, slam.datasets, slam.metrics, slam.baseline;"
        "bad=[m for m in ('torch','rerun','open3d') if m in sys.modules]; print(bad); assert not bad"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_cli_help_imports_nothing_heavy():
    code = "import sys, app.cli; bad=[m for m in ('torch','cv2','rerun','open3d','gtsam') if m in sys.modules]; assert not bad, bad"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
