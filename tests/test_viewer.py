"""The rerun viewer: a synthetic run recorded to .rrd and read back with rerun's own reader."""

from __future__ import annotations

import csv
import json
import socket
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from app.config import load_config  # noqa: E402
from app.pipeline import Pipeline  # noqa: E402
from app.viewer import NullViewer  # noqa: E402
from app.viewer_rerun import RerunViewer, ViewerError, _ate_rmse, build_viewer, finish_viewer, view_results  # noqa: E402
from slam.frontend import FrameResult  # noqa: E402
from slam.metrics import ate  # noqa: E402
from slam.types import Camera, Frame  # noqa: E402


def read_rrd(path: Path) -> dict[str, list[dict]]:
    """Every logged row per entity path: {'frame': int | None, 'static': bool, component: arrow value}."""
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names if n not in ("rerun.controls.RowId", "log_time", "time")]
        for i in range(rb.num_rows):
            row = {"static": chunk.is_static, "frame": None}
            for n in names:
                v = rb.column(n)[i]
                row[n] = v.as_py() if n == "frame" else v
            rows[chunk.entity_path].append(row)
    for r in rows.values():
        r.sort(key=lambda row: -1 if row["frame"] is None else row["frame"])
    return rows


def with_component(rows: list[dict], component: str) -> list[dict]:
    return [r for r in rows if component in r and r[component].is_valid]


def n_values(row: dict, component: str) -> int:
    return len(row[component].values)


def values(row: dict, component: str) -> np.ndarray:
    return np.asarray(row[component].values.to_pylist())


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viewer")
    # The oracle detector (the scene's own boxes) feeds the real semantic map cheaply; no loop encoder.
    # --sync: what is logged on which frame is the viewer's policy, not the worker threads' timing.
    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": 30, "width": 320, "height": 240}},
                             "output": {"out_dir": str(tmp)}, "detector": {"name": "oracle"}, "loops": {"encoder": "none"},
                             "slam": {"concurrent": False}})
    viewer = RerunViewer("rrd", rrd_path=tmp / "run.rrd")
    pipeline = Pipeline(cfg, viewer=viewer)
    summary = pipeline.run(progress=False)
    return SimpleNamespace(pipeline=pipeline, summary=summary, viewer=viewer, rrd=tmp / "run.rrd", rows=read_rrd(tmp / "run.rrd"))


def test_entity_tree_of_a_recorded_run(recorded_run):
    rows = recorded_run.rows
    for path in ["/world", "/world/camera", "/world/camera/image", "/world/camera/keypoints", "/world/camera/depth",
                 "/world/camera/gt_boxes", "/world/trajectory/estimated", "/world/trajectory/gt", "/world/map/points",
                 "/plots/tracking/inliers", "/plots/map/keyframes", "/plots/timing_ms/features", "/plots/timing_ms/viewer",
                 "/plots/error/ate_m"]:
        assert path in rows, path
    assert with_component(rows["/world"], "ViewCoordinates:xyz")[0]["static"]
    assert with_component(rows["/world/camera"], "Pinhole:image_from_camera")
    assert with_component(rows["/world/trajectory/gt"], "LineStrips3D:strips")[0]["static"]
    # The recording carries the default blueprint.
    assert RrdReader(recorded_run.rrd).blueprints()


def test_counts_match_the_run(recorded_run):
    rows, p, s = recorded_run.rows, recorded_run.pipeline, recorded_run.summary
    # Every frame on the frame timeline, with its pose.
    poses = with_component(rows["/world/camera"], "Transform3D:translation")
    assert [r["frame"] for r in poses] == list(p.indices)
    assert len(poses) == s.n_frames == recorded_run.viewer.n_frames_logged
    last = p.trajectory[-1][2]
    np.testing.assert_allclose(values(poses[-1], "Transform3D:translation")[0], last[:3, 3], atol=1e-5)
    inliers = with_component(rows["/plots/tracking/inliers"], "Scalars:scalars")
    assert len(inliers) == s.n_frames

    # One frustum entity per keyframe.
    kf_ids = {int(k.rsplit("/", 1)[1]) for k in rows if k.startswith("/world/keyframes/")}
    assert kf_ids == {kf.id for kf in p.system.keyframes}
    assert s.n_keyframes == len(kf_ids) >= 3

    # The last map log holds every live map point.
    maps = with_component(rows["/world/map/points"], "Points3D:positions")
    assert n_values(maps[-1], "Points3D:positions") == p.system.frontend.map.n_alive == s.n_map_points
    # Map logs only on keyframes (plus the final one at close).
    kf_frames = {kf.frame_index for kf in p.system.keyframes}
    assert {r["frame"] for r in maps} <= kf_frames | {p.indices[-1]}

    # The estimated trajectory's last log covers every frame; the running ATE is small on exact depth.
    traj = with_component(rows["/world/trajectory/estimated"], "LineStrips3D:strips")[-1]
    assert len(traj["LineStrips3D:strips"].values[0].values) == s.n_frames
    ate = with_component(rows["/plots/error/ate_m"], "Scalars:scalars")
    assert 0.0 <= ate[-1]["Scalars:scalars"].values[0].as_py() < 0.1


def test_concurrent_run_logs_every_keyframes_detections_on_its_frame(tmp_path):
    """Concurrent mode: the detector runs after the keyframe's frame was shown; its boxes still land
    on the keyframe's frame in the recording, and the map on the last frame holds every live point."""
    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": 30, "width": 320, "height": 240}},
                             "output": {"out_dir": str(tmp_path)}, "detector": {"name": "oracle"}, "loops": {"encoder": "none"}})
    viewer = RerunViewer("rrd", rrd_path=tmp_path / "run.rrd")
    p = Pipeline(cfg, viewer=viewer)
    s = p.run(progress=False)
    assert s.metrics["concurrency"]["mode"] == "concurrent"
    rows = read_rrd(tmp_path / "run.rrd")
    kf_frame = {kf.id: kf.frame_index for kf in p.system.keyframes}
    det_rows = {r["frame"] for r in with_component(rows["/world/camera/detections"], "Boxes2D:half_sizes")}
    assert det_rows == {kf_frame[k] for k, d in p.semantic.detections_by_kf.items()} and len(det_rows) == s.n_keyframes
    maps = with_component(rows["/world/map/points"], "Points3D:positions")
    assert n_values(maps[-1], "Points3D:positions") == p.system.frontend.map.n_alive


def test_semantic_map_in_the_recording(recorded_run):
    """Detections on keyframes, the map coloured by class, objects: as the run's SemanticMap has them."""
    rows, p = recorded_run.rows, recorded_run.pipeline
    sem = p.semantic
    kf_frame = {kf.id: kf.frame_index for kf in p.system.keyframes}
    det_rows = {r["frame"]: r for r in with_component(rows["/world/camera/detections"], "Boxes2D:half_sizes")}
    assert set(det_rows) == {kf_frame[k] for k in sem.detections_by_kf}
    # The last keyframe's image and boxes persist in their own view (never cleared between keyframes).
    kf_det = {r["frame"] for r in with_component(rows["/keyframe/detections"], "Boxes2D:half_sizes")}
    assert kf_det == set(det_rows)
    assert {r["frame"] for r in rows["/keyframe/image"]} == kf_det
    assert not any("Clear:is_recursive" in r for r in rows["/keyframe/detections"])
    for k, d in sem.detections_by_kf.items():
        names = [d.class_names[c] for c, p_ in zip(d.class_ids, d.scores) if p_ >= recorded_run.viewer.cfg.min_detection_score]
        got = det_rows[kf_frame[k]]["Boxes2D:labels"].values.to_pylist() if len(d) else []
        assert [g.rsplit(" ", 1)[0] for g in got] == names
    # Points with a label (not background) carry a non-zero class id in the last map log.
    maps = with_component(rows["/world/map/points"], "Points3D:positions")
    ids = values(maps[-1], "Points3D:class_ids")
    alive = p.system.frontend.map.alive
    labelled = sem.point_labels[:len(alive)][alive] > 0
    assert labelled.any() and np.array_equal(ids > 0, labelled)
    objs = with_component(rows["/world/objects"], "Boxes3D:labels")[-1]["Boxes3D:labels"].values.to_pylist()
    assert sorted(o.split(" #")[0] for o in objs) == sorted(o.class_name for o in sem.objects)


def _fake_state(n_points: int = 40):
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, 3] = [0.5, 0.0, 0.2]
    kfs = [SimpleNamespace(id=0, frame_index=0, T_world_cam=T0.copy()), SimpleNamespace(id=1, frame_index=1, T_world_cam=T1.copy())]
    rng = np.random.default_rng(0)
    alive = np.ones(n_points, bool)
    alive[:5] = False
    mp = SimpleNamespace(xyz=rng.normal(size=(n_points, 3)) + [0, 0, 3], color=rng.integers(0, 255, (n_points, 3), dtype=np.uint8), alive=alive)
    mp.n_alive = int(alive.sum())
    labels = np.full(n_points, -1)
    labels[10:20] = 1
    semantic = SimpleNamespace(
        class_names=["person", "chair"], point_labels=labels,
        detections={0: {"boxes_xyxy": np.array([[4, 4, 30, 20]], np.float32), "labels": ["chair"], "scores": [0.9]}},
        objects=[{"class_name": "chair", "instance_id": 3, "center_world": [0, 0, 3], "size_m": [0.5, 0.5, 1.0], "R_world_obj": np.eye(3)}],
    )
    backend = SimpleNamespace(loop_records=[])
    state = SimpleNamespace(system=SimpleNamespace(keyframes=[], frontend=SimpleNamespace(map=mp)), backend=backend, semantic=semantic, trajectory=[])
    state.final_poses = lambda: (np.arange(len(state.trajectory), dtype=float), np.array([kfs[min(i, len(state.system.keyframes) - 1)].T_world_cam for i in range(len(state.trajectory))]))
    return state, kfs


def _result(i: int, T: np.ndarray, kf: int | None) -> FrameResult:
    uv = np.array([[10.0, 10.0], [20.0, 30.0], [40.0, 5.0]])
    return FrameResult(i, i / 30.0, T, "OK", 3, 2, uv, np.array([True, True, False]), keyframe_id=kf, timings_ms={"features": 1.0})


def test_loops_objects_detections_and_corrections(tmp_path):
    """Adapters for the back end and the semantic map; after a correction everything is logged again."""
    cam = Camera(K=np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), width=64, height=48)
    state, kfs = _fake_state()
    v = RerunViewer("rrd", rrd_path=tmp_path / "fake.rrd")
    v.start(cam, None)
    rgb = np.zeros((48, 64, 3), np.uint8)
    depth = np.full((48, 64), 3.0, np.float32)
    for i in range(4):
        if i < 2:
            state.system.keyframes.append(kfs[i])
        if i == 2:  # a loop closes: keyframe 1 moves, one accepted and one rejected candidate
            kfs[1].T_world_cam[:3, 3] = [0.4, 0.0, 0.1]
            state.backend.loop_records = [{"query_kf": 1, "match_kf": 0, "status": "accepted"}, {"query_kf": 1, "match_kf": 0, "status": "rejected"}]
        state.trajectory.append(i)
        T = kfs[min(i, 1)].T_world_cam
        v.update(Frame(i, i / 30.0, rgb), _result(i, T, i if i < 2 else None), depth, state)
    v.close()
    rows = read_rrd(tmp_path / "fake.rrd")

    # Keyframe 1: logged when created and again after the correction.
    tf = with_component(rows["/world/keyframes/1"], "Transform3D:translation")
    assert [r["frame"] for r in tf] == [1, 2]
    np.testing.assert_allclose(values(tf[-1], "Transform3D:translation")[0], [0.4, 0.0, 0.1], atol=1e-6)
    maps = with_component(rows["/world/map/points"], "Points3D:positions")
    assert 2 in [r["frame"] for r in maps]
    assert 2 in [r["frame"] for r in with_component(rows["/world/trajectory/estimated"], "LineStrips3D:strips")]

    # Map coloured by class: our ids, 0 for unlabelled, the class names in the AnnotationContext.
    last = maps[-1]
    assert n_values(last, "Points3D:positions") == state.system.frontend.map.n_alive
    ids = values(last, "Points3D:class_ids")
    ctx = str(with_component(rows["/world"], "AnnotationContext:context")[-1]["AnnotationContext:context"])
    assert "chair" in ctx and "unlabelled" in ctx
    assert (ids[5:15] > 0).all() and (ids[15:] == 0).all()

    # Loops in two entities, one strip each.
    for path in ("/world/loops/accepted", "/world/loops/rejected"):
        strips = with_component(rows[path], "LineStrips3D:strips")
        assert len(strips[-1]["LineStrips3D:strips"].values) == 1, path
    # Detections on the keyframe, cleared on the next frame; objects with labels.
    det = with_component(rows["/world/camera/detections"], "Boxes2D:labels")
    assert det[0]["frame"] == 0 and det[0]["Boxes2D:labels"].values.to_pylist() == ["chair 0.90"]
    assert any(r["frame"] == 1 and "Clear:is_recursive" in r for r in rows["/world/camera/detections"])
    obj = with_component(rows["/world/objects"], "Boxes3D:labels")
    assert obj[-1]["Boxes3D:labels"].values.to_pylist() == ["chair #3"]


def test_view_results_rebuilds_a_run(recorded_run, tmp_path):
    run_dir = recorded_run.summary.run_dir
    kf_rows = list(csv.DictReader(open(run_dir / "keyframes.csv")))
    (run_dir / "loops.csv").write_text("query_kf,match_kf,status\n5,0,accepted\n6,1,rejected\n")
    (run_dir / "objects.json").write_text(json.dumps([{"class_name": "cat", "center": [0, 0, 2], "size": [1, 1, 1]}]))
    out = view_results(run_dir, rrd_out=tmp_path / "view.rrd")
    rows = read_rrd(Path(out))
    n_pts = len(np.load(run_dir / "map_points.npz")["xyz"])
    assert n_values(with_component(rows["/world/map/points"], "Points3D:positions")[-1], "Points3D:positions") == n_pts
    assert len([k for k in rows if k.startswith("/world/keyframes/")]) == len(kf_rows)
    assert len(with_component(rows["/world/camera"], "Transform3D:translation")) == recorded_run.summary.n_frames
    assert with_component(rows["/world/loops/accepted"], "LineStrips3D:strips")
    assert with_component(rows["/world/objects"], "Boxes3D:labels")[-1]["Boxes3D:labels"].values.to_pylist() == ["cat"]
    assert RrdReader(out).blueprints()


def test_finish_links_the_recording_and_view_reopens_it(recorded_run, monkeypatch):
    run_dir = recorded_run.summary.run_dir
    finish_viewer(recorded_run.viewer, run_dir)
    assert (run_dir / "recording.rrd").resolve() == recorded_run.rrd.resolve()
    # Without a display the native viewer cannot open: one clear error, not a hang.
    monkeypatch.setattr("app.viewer_rerun.has_display", lambda: False)
    with pytest.raises(ViewerError, match="--serve"):
        view_results(run_dir)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_build_viewer_modes_and_serve(monkeypatch, tmp_path):
    assert isinstance(build_viewer(False, None, False), NullViewer)
    assert build_viewer(False, tmp_path / "a.rrd", False).mode == "rrd"
    port = _free_port()
    monkeypatch.setattr("app.viewer_rerun.has_display", lambda: False)
    with pytest.raises(ViewerError, match="--rrd"):
        build_viewer(True, None, False, grpc_port=port)
    v = build_viewer(False, tmp_path / "b.rrd", True, grpc_port=port, web_port=_free_port())
    assert v.mode == "serve" and v.rrd_path == tmp_path / "b.rrd" and "127.0.0.1" in v.web_url
    # Serving binds on localhost only and also records.
    v.start(Camera(K=np.eye(3), width=8, height=8), None)
    with socket.create_connection(("127.0.0.1", port), timeout=2):
        pass
    v.close()
    v.rec.disconnect()
    assert (tmp_path / "b.rrd").stat().st_size > 0
    with pytest.raises(ViewerError):
        RerunViewer("rrd")
    with pytest.raises(Exception):
        RerunViewer("rrd", rrd_path=tmp_path / "c.rrd", no_such_option=1)


def test_running_ate_matches_metrics_ate():
    rng = np.random.default_rng(1)
    gt = np.tile(np.eye(4), (40, 1, 1))
    gt[:, :3, 3] = np.cumsum(rng.normal(size=(40, 3)), axis=0)
    est = gt.copy()
    c, s = np.cos(0.4), np.sin(0.4)
    est[:, :3, 3] = gt[:, :3, 3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [1.0, -2.0, 0.5] + rng.normal(scale=0.02, size=(40, 3))
    assert _ate_rmse(est[:, :3, 3], gt[:, :3, 3]) == pytest.approx(ate(est, gt, align="se3")["rmse"], rel=1e-9)
    assert _ate_rmse(np.zeros((3, 3)), np.zeros((3, 3))) is None


def test_a_loaded_map_is_shown_from_the_first_frame(recorded_run, tmp_path):
    """--map --localize: the saved map's points and keyframes are in the recording from the first frame on."""
    cfg = load_config(None, {"dataset": {"loader": "synthetic", "options": {"n_frames": 30, "width": 320, "height": 240},
                                         "start": 10, "n_frames": 5},
                             "output": {"out_dir": str(tmp_path)}, "detector": {"name": "oracle"}, "loops": {"encoder": "none"},
                             "map": {"load": str(recorded_run.summary.run_dir), "localize": True}})
    viewer = RerunViewer("rrd", rrd_path=tmp_path / "loc.rrd")
    p = Pipeline(cfg, viewer=viewer)
    s = p.run(progress=False)
    assert s.n_tracked == 5
    rows = read_rrd(tmp_path / "loc.rrd")
    maps = with_component(rows["/world/map/points"], "Points3D:positions")
    assert maps[0]["frame"] == 10
    assert n_values(maps[0], "Points3D:positions") == p.system.frontend.map.n_alive == recorded_run.summary.n_map_points
    kf_ids = {int(k.rsplit("/", 1)[1]) for k in rows if k.startswith("/world/keyframes/")}
    assert kf_ids == {kf.id for kf in recorded_run.pipeline.system.keyframes}
