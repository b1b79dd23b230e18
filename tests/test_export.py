"""Exports of a results folder: PLY/PCD read back by open3d, objects.json against its schema,
the COLMAP model read back by pycolmap."""

from __future__ import annotations

import json

import numpy as np
import pytest

from maps.export import ObjectsFile, export, load_objects, load_semantic_cloud, read_keyframes_csv
from slam.errors import ExportError


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A 30-frame synthetic run through the real pipeline, with the oracle semantic map written."""
    from app.config import load_config
    from app.pipeline import Pipeline
    from maps.oracle import OracleDetector
    from maps.semantic_map import SemanticConfig, SemanticMap

    out = tmp_path_factory.mktemp("results")
    cfg = load_config(overrides={"dataset": {"loader": "synthetic", "options": {"n_frames": 30, "width": 320, "height": 240}},
                                 "output": {"out_dir": str(out)}})
    pipe = Pipeline(cfg)
    sem = SemanticMap(SemanticConfig(), OracleDetector(), pipe.dataset.camera).attach(pipe.system)
    summary = pipe.run(progress=False)
    sem.write(summary.run_dir)
    return summary.run_dir


@pytest.mark.parametrize("fmt", ["ply", "pcd"])
def test_point_cloud_round_trip(run_dir, fmt):
    import open3d as o3d

    path = export(run_dir, fmt)
    cloud = load_semantic_cloud(run_dir)
    pc = o3d.t.io.read_point_cloud(str(path))
    assert set(pc.point) == {"positions", "colors", "label", "confidence", "instance"}
    n = len(cloud["xyz"])
    assert pc.point.positions.shape[0] == n and n > 1000
    assert np.allclose(pc.point.positions.numpy(), cloud["xyz"], atol=1e-5)
    assert np.array_equal(pc.point.colors.numpy(), cloud["rgb"])
    assert np.array_equal(pc.point.label.numpy().ravel(), cloud["label"])
    assert np.array_equal(pc.point.instance.numpy().ravel(), cloud["instance"])
    assert np.allclose(pc.point.confidence.numpy().ravel(), cloud["confidence"])
    labels = pc.point.label.numpy().ravel()
    assert (labels > 0).sum() > 500 and set(np.unique(pc.point.instance.numpy())) >= {-1, 1}
    side = json.loads(path.with_name(path.name + ".labels.json").read_text())
    assert side["label_names"][0] == "background" and side["label_names"][1] == "person"
    header = path.read_bytes()[:4000].decode("latin-1")
    assert "label 1 person" in header


def test_objects_json_schema(run_dir, tmp_path):
    path = export(run_dir, "objects", tmp_path / "objects.json")
    objs = load_objects(path)
    assert isinstance(objs, ObjectsFile) and objs.oracle
    assert {o.class_ for o in objs.objects} <= {"person", "motorcycle", "cat", "cup", "book"} and objs.objects
    for o in objs.objects:
        R = np.array(o.R_world_obj)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and all(s >= 0 for s in o.size_m) and o.keyframes
    bad = json.loads(path.read_text())
    bad["objects"][0]["score"] = 2.0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(ExportError, match="not a valid objects.json"):
        load_objects(tmp_path / "bad.json")


def test_colmap_model_read_back(run_dir):
    import pycolmap

    out = export(run_dir, "colmap")
    rec = pycolmap.Reconstruction(str(out))
    kfs = read_keyframes_csv(run_dir / "keyframes.csv")
    assert rec.num_reg_images() == len(kfs) and rec.num_cameras() == 1
    assert rec.num_points3D() > 1000
    assert rec.compute_mean_track_length() >= 2
    # Exact synthetic depth and poses: the map points reproject onto their keypoints.
    assert rec.compute_mean_reprojection_error() < 1.0
    kf_id, _, T_world_cam = kfs[3]
    image = rec.image(kf_id + 1)
    assert np.allclose(image.cam_from_world().matrix(), np.linalg.inv(T_world_cam)[:3], atol=1e-6)


def test_export_errors(run_dir, tmp_path):
    with pytest.raises(ExportError, match="unknown export format"):
        export(run_dir, "obj")
    with pytest.raises(ExportError, match="not found"):
        export(tmp_path / "nope", "ply")
    # A run without the semantic map still exports its points, unlabelled.
    (tmp_path / "plain").mkdir()
    mp = np.load(run_dir / "map_points.npz")
    np.savez(tmp_path / "plain" / "map_points.npz", **{k: mp[k] for k in mp.files})
    cloud = load_semantic_cloud(tmp_path / "plain")
    assert np.all(cloud["label"] == 0) and np.all(cloud["instance"] == -1)
    with pytest.raises(ExportError, match="objects.json"):
        export(tmp_path / "plain", "objects")
    with pytest.raises(ExportError, match="camera.json"):
        export(tmp_path / "plain", "colmap")
