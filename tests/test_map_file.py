"""The saved map (maps/map_file.py): round trip, a second session, localisation, bad files, ``maps info``."""

import csv
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from app.config import load_config
from app.pipeline import Pipeline
from conftest import run_cli
from maps.map_file import MAP_FILE, SCHEMA_VERSION, map_contents, read_map, restore_map, save_map
from slam.errors import MapError
from slam.metrics import evaluate

SCENE = {"n_frames": 80, "width": 320, "height": 240}


def _cfg(out: Path, start: int = 0, n: int | None = None, **over):
    # --sync: these tests check which frame relocalises or merges, which the worker threads' timing can shift.
    data = {"dataset": {"loader": "synthetic", "options": SCENE, "start": start, "n_frames": n},
            "slam": {"depth": {"source": "sensor"}, "concurrent": False}, "detector": {"name": "oracle"},
            "loops": {"encoder": "orb_bow"}, "output": {"out_dir": str(out), "plots": False}}
    for k, v in over.items():
        data[k] = v
    return load_config(None, data)


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """A first session over frames 0-39 of the synthetic loop, with its map file."""
    out = tmp_path_factory.mktemp("first")
    summary = Pipeline(_cfg(out, 0, 40)).run(progress=False)
    assert summary.status == "finished"
    return summary.run_dir


def test_every_results_folder_has_a_map_that_reads(mapped):
    saved = read_map(mapped)
    m = saved.manifest
    assert m["format"] == "semslam-map" and m["schema_version"] == SCHEMA_VERSION
    assert m["counts"]["keyframes"] == len(saved.arrays["kf.id"]) > 3
    assert m["counts"]["place_vectors"] == m["counts"]["keyframes"]
    assert m["place_db"]["storage"] == "sparse"
    assert m["semantic"]["detector"].startswith("oracle") and m["counts"]["objects"] >= 1
    assert m["sessions"][0]["frames"] == [0, 39]
    metrics = json.loads((mapped / "metrics.json").read_text())
    assert metrics["map"]["saved_bytes"] == (mapped / MAP_FILE).stat().st_size


def test_round_trip_restores_every_part(mapped, tmp_path):
    """Load into a fresh system, save again: every array and the manifest's counts come back equal."""
    saved = read_map(mapped / MAP_FILE)
    p = Pipeline(_cfg(tmp_path))
    restore_map(saved, p.system, p.backend, p.semantic)
    fe = p.system.frontend
    assert len(fe.keyframes) == saved.manifest["counts"]["keyframes"]
    assert fe.map.n_alive == saved.manifest["counts"]["map_points_alive"]
    # The observations agree in both directions (point -> keyframe -> keypoint -> point).
    for pt in np.nonzero(fe.map.alive)[0][:200].tolist():
        for k, kp in fe.map.obs[pt].items():
            assert fe.keyframes[k].point_ids[kp] == pt
    manifest, arrays = map_contents(p.system, p.backend, p.semantic, saved.manifest["dataset"], sessions=saved.manifest["sessions"])
    assert set(arrays) == set(saved.arrays)
    for k, v in saved.arrays.items():
        if k.startswith("pg.values") or k.startswith("pg.priors"):
            np.testing.assert_allclose(arrays[k], v, atol=1e-12, err_msg=k)  # through GTSAM's Rot3 and back
        else:
            np.testing.assert_array_equal(arrays[k], v, err_msg=k)
    assert manifest["counts"] == saved.manifest["counts"]
    assert len(manifest["objects"]) == len(saved.manifest["objects"])
    # The place database answers a query as before: the stored vector of keyframe 3 scores itself highest.
    places = p.backend.loop_closer.encoder
    ids, scores = places.query(places.descriptors[3])
    assert ids[np.argmax(scores)] == 3


def test_second_session_relocalises_and_keeps_mapping(mapped, tmp_path):
    """Frames 40-79 with --map: the first frame relocalises into the loaded map, new keyframes join it,
    and the loop back to the start closes across the two sessions."""
    saved = read_map(mapped)
    n0 = saved.manifest["counts"]["keyframes"]
    p = Pipeline(_cfg(tmp_path, 40, 40, map={"load": str(mapped)}))
    summary = p.run(progress=False)
    assert summary.status == "finished", summary.error
    assert p.trajectory and summary.n_lost == 0
    rows = (summary.run_dir / "timings.csv").read_text().splitlines()
    assert ",RELOCALIZED," in rows[1] or "RELOCALIZED" in rows[1].split(",")
    assert summary.n_keyframes > n0
    m = summary.metrics
    assert m["trajectory"]["ate_se3"]["rmse"] < 0.05
    after = read_map(summary.run_dir)
    assert after.manifest["counts"]["keyframes"] == summary.n_keyframes
    assert [s["frames"] for s in after.manifest["sessions"]] == [[0, 39], [40, 79]]
    # The first new keyframe observes points of the loaded map: one map, not two.
    a = after.arrays
    first_new = slice(int(a["kf.offset"][n0]), int(a["kf.offset"][n0 + 1]))
    pid = a["feat.point_id"][first_new]
    assert (a["pt.ref_kf"][pid[pid >= 0]] < n0).sum() > 50


def test_localize_adds_nothing_and_tracks_every_frame(mapped, tmp_path):
    saved = read_map(mapped)
    p = Pipeline(_cfg(tmp_path, 10, 25, map={"load": str(mapped), "localize": True}))
    summary = p.run(progress=False)
    assert summary.status == "finished", summary.error
    assert summary.n_lost == 0 and summary.n_tracked == 25
    assert summary.n_keyframes == saved.manifest["counts"]["keyframes"]
    assert summary.n_map_points == saved.manifest["counts"]["map_points_alive"]
    assert summary.metrics["trajectory"]["ate_se3"]["rmse"] < 0.02
    assert summary.metrics["map"]["localize_only"] is True


class _NeverRelocalizes:
    """Stand-in relocaliser that finds no pose: the frames come from a place the map does not know."""

    n_calls = 0

    def hypotheses(self, rgb, feats):
        self.n_calls += 1
        return iter(())


def test_a_session_that_cannot_relocalise_starts_a_new_map_which_then_merges(mapped, tmp_path):
    """The relocaliser finds nothing: after max_lost_frames a new map (id 1, its own graph component)
    starts; the place is the loaded map's, so place recognition merges it into map 0 at once."""
    saved = read_map(mapped)
    n0 = saved.manifest["counts"]["keyframes"]
    before = saved.arrays["kf.T_world_cam"]
    p = Pipeline(_cfg(tmp_path, 40, 20, map={"load": str(mapped)}))
    p.system.frontend.relocalizer = _NeverRelocalizes()
    summary = p.run(progress=False)
    lost = p.system.frontend.cfg.max_lost_frames
    rows = list(csv.DictReader(open(summary.run_dir / "timings.csv")))
    states = [r["state"] for r in rows]
    assert states[: lost - 1] == ["LOST"] * (lost - 1) and states[lost - 1] == "INIT"
    merged = [r for r in csv.DictReader(open(summary.run_dir / "loops.csv")) if "map 1 merged into map 0" in r["detail"]]
    assert len(merged) == 1 and int(merged[0]["match_kf"]) < n0 <= int(merged[0]["query_kf"])
    kfs = p.system.keyframes
    assert len(kfs) > n0 and {kf.map_id for kf in kfs} == {0}
    # Nothing of the loaded map was lost, and the new keyframes sit in its frame of reference.
    assert summary.n_map_points > saved.manifest["counts"]["map_points_alive"]
    np.testing.assert_allclose(kfs[0].T_world_cam, before[0], atol=1e-6)
    ok = np.array([s != "LOST" for s in states])
    ts, poses = p.final_poses()
    ds = p.dataset
    idx = np.array([int(r["frame_index"]) for r in rows])
    assert evaluate(ts[ok], poses[ok], ds.timestamps_s[idx[ok]], ds.gt_poses[idx[ok]])["ate_se3"]["rmse"] < 0.05
    gt_first = ds.gt_poses[0]
    # Anchored on the loaded map's frame (its first camera): the new keyframes' positions match ground truth.
    for kf in kfs[n0:]:
        gt = np.linalg.inv(gt_first) @ ds.gt_poses[kf.frame_index]
        assert np.linalg.norm(kf.T_world_cam[:3, 3] - gt[:3, 3]) < 0.05, kf.id


def test_map_for_another_camera_is_refused(mapped, tmp_path):
    cfg = _cfg(tmp_path, map={"load": str(mapped)})
    cfg.dataset.options = {**SCENE, "width": 160, "height": 120}
    with pytest.raises(MapError, match="camera"):
        Pipeline(cfg)


def test_localize_needs_a_map(tmp_path):
    from slam.errors import ConfigError

    with pytest.raises(ConfigError, match="--localize needs --map"):
        Pipeline(_cfg(tmp_path, map={"localize": True}))


# ----------------------------------------------------------------- bad map files, one line each
def _newer(src: Path, dst: Path) -> Path:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    manifest = json.loads(bytes(arrays.pop("manifest")).decode())
    manifest["schema_version"] = SCHEMA_VERSION + 1
    return save_map(dst, manifest, arrays)


@pytest.mark.parametrize("kind, needle", [
    ("truncated", "the zip is truncated or damaged"),
    ("other_npz", "not a semslam map (no manifest"),
    ("text", "not a map (not a zip archive)"),
    ("newer", f"map schema version {SCHEMA_VERSION + 1} is newer than this semslam reads ({SCHEMA_VERSION})"),
    ("missing", "no such map file"),
    ("empty", "not a map (empty)"),
])
def test_bad_map_files_fail_with_one_line(mapped, tmp_path, capsys, kind, needle):
    src = mapped / MAP_FILE
    bad = tmp_path / "bad.npz"
    if kind == "truncated":
        data = src.read_bytes()
        bad.write_bytes(data[: len(data) // 2])
    elif kind == "other_npz":
        bad = mapped / "map_points.npz"
    elif kind == "text":
        bad.write_text("kf_id,frame_index\n0,0\n")
    elif kind == "empty":
        bad.write_bytes(b"")
    elif kind == "newer":
        _newer(src, bad)
    else:
        bad = tmp_path / "nothing.npz"
    for args in (["maps", "info", bad], ["run", "synthetic", "--opt", "width=320", "--opt", "height=240", "-n", "2",
                                        "--map", bad, "-o", tmp_path / "out", "--no-progress"]):
        r = run_cli(capsys, *args)
        code, out, err = r.code, r.out, r.err
        lines = [x for x in err.splitlines() if x.startswith("semslam:")]
        assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
        assert lines[0].startswith("semslam: error:") and needle in lines[0] and str(bad) in lines[0], lines[0]


def test_a_damaged_member_is_one_line(mapped, tmp_path):
    """A zip whose central directory is intact but an array member is cut: still one MapError."""
    src = mapped / MAP_FILE
    bad = tmp_path / "damaged.npz"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "pt.xyz.npy":
                data = data[: len(data) // 3]
            zout.writestr(item, data)
    with pytest.raises(MapError, match="damaged"):
        read_map(bad)


def test_maps_info_prints_the_figures(mapped, capsys):
    r = run_cli(capsys, "maps", "info", mapped)
    code, out, err = r.code, r.out, r.err
    assert code == 0, err
    m = read_map(mapped).manifest
    assert f"schema {SCHEMA_VERSION}" in out
    assert f"keyframes  {m['counts']['keyframes']} " in out
    assert f"{m['counts']['map_points_alive']} alive" in out
    assert "OrbBowPlaceEncoder, sparse" in out
    r = run_cli(capsys, "maps", "info", mapped, "--json")
    code, out = r.code, r.out
    info = json.loads(out)
    assert info["counts"] == m["counts"] and info["bytes_per_keyframe"] > 0
