"""The command line reads well: flags without a type, defaults in --help, loader descriptions whole."""

import subprocess
import sys

import pytest


def cli(*args):
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, timeout=120,
                          env={**__import__("os").environ, "COLUMNS": "120"})


@pytest.mark.parametrize("command", [["run"], ["demo"], ["eval"], ["eval-loops"], ["weights", "fetch"]])
def test_help_shows_flags_without_a_bool_type_and_with_defaults(command):
    out = cli(*command, "--help").stdout
    assert "--help" in out and "<bool>" not in out
    if command == ["demo"]:
        assert "[default: 300]" in out and "[default: progress]" in out
    if command == ["eval"]:
        assert "se3|sim3|none" in out and "[default: se3]" in out and "auto|tum|kitti|euroc" in out


def test_datasets_lists_each_loader_with_its_whole_description_and_presets():
    out = cli("datasets").stdout
    # NYU's summary introduces a list of three forms: all three are printed, not only the "...:" line.
    assert "nyu_depth_v2_labeled.mat" in out and "r-<t>-<n>.ppm" in out and "RGB images (no depth)" in out
    assert "configs/kitti_stereo.yaml, configs/kitti_mono.yaml" in out and "configs/euroc_stereo.yaml" in out
