"""Concurrency (``slam.concurrency``): --sync is deterministic, the concurrent mode loses no keyframe,
a worker's error or a Ctrl-C still leaves a readable result, and the BA process solves as in-process BA."""

import json
import threading
import time

import numpy as np
import pytest

from app.config import load_config
from app.pipeline import Pipeline
from slam.bundle_adjustment import BundleAdjustmentConfig, bundle_adjust
from slam.concurrency import BundleAdjustProcess, KeyframeWorker, MapLock, Prefetcher, WorkerError
from slam.metrics import read_tum


def _cfg(tmp_path, concurrent: bool, n_frames: int = 60, **over):
    base = {"dataset": {"loader": "synthetic", "options": {"n_frames": n_frames, "width": 320, "height": 240}},
            "slam": {"depth": {"source": "sensor"}, "concurrent": concurrent},
            "detector": {"name": "oracle"}, "output": {"out_dir": str(tmp_path), "plots": False}}
    base.update(over)
    return load_config(None, base)


def test_sync_runs_are_identical(tmp_path):
    """--sync: two runs of the same frames (two ``semslam run --sync`` processes) give bit-identical
    poses, the same map and the same objects."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    preset = tmp_path / "oracle.yaml"  # the synthetic scene's labels as the detector (a stand-in): objects without weights
    preset.write_text("detector:\n  name: oracle\n")
    dirs = []
    for k in range(2):
        out = tmp_path / str(k)
        r = subprocess.run([sys.executable, "-m", "app.cli", "run", "synthetic", "-c", str(preset), "--opt", "n_frames=60", "--opt", "width=320",
                            "--opt", "height=240", "--sync", "--no-progress", "-o", str(out)], cwd=repo, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        dirs.append(next(out.rglob("metrics.json")).parent)
    (t0, P0), (t1, P1) = (read_tum(d / "poses_tum.txt") for d in dirs)
    assert np.array_equal(P0, P1) and np.array_equal(t0, t1) and len(t0) == 60
    m0, m1 = (json.loads((d / "metrics.json").read_text()) for d in dirs)
    assert (m0["keyframes"], m0["map_points"]) == (m1["keyframes"], m1["map_points"])
    assert m0["concurrency"] == {"mode": "sync"}
    # The semantic files too (their writes are scheduled by keyframe counts, not by time).
    objects = [json.loads((d / "objects.json").read_text()) for d in dirs]
    assert objects[0]["oracle"] and objects[0]["objects"] and objects[0] == objects[1]


@pytest.mark.parametrize("track_during_ba", [False, True])
def test_concurrent_run_maps_and_dispatches_every_keyframe(tmp_path, track_during_ba):
    """Every keyframe goes through local mapping and every listener once, none dropped; the
    trajectory is the sync run's within 5 % (same frames). ``track_during_ba``: the tracker goes on
    during each keyframe's BA and a new keyframe waits for it; its trajectory within a loose bound."""
    cfg = _cfg(tmp_path / "c", True)
    cfg = cfg.model_copy(update={"slam": cfg.slam.model_copy(update={"track_during_ba": track_during_ba})})
    p = Pipeline(cfg)
    # BA goes to a child process only when the tracker runs beside it; else the mapping thread solves it.
    assert (p.system._ba_process is not None) == track_during_ba
    seen = []
    p.system.add_keyframe_listener(lambda kf, frame, depth: seen.append(kf.id))
    s = p.run(progress=False)
    assert s.status == "finished"
    c = s.metrics["concurrency"]
    assert c["mode"] == "concurrent" and c["dropped"] == 0
    assert c["submitted"] == c["done"] == s.n_keyframes == c["local_mapping"]["done"] == c["listeners"]["done"]
    assert sorted(seen) == list(range(s.n_keyframes)) and not p.system.frontend.pending_mapping
    assert p.semantic.summary()["keyframes"] == s.n_keyframes
    ate_c = s.metrics["trajectory"]["ate_se3"]["rmse"]
    ate_s = Pipeline(_cfg(tmp_path / "s", False)).run(progress=False).metrics["trajectory"]["ate_se3"]["rmse"]
    # Local BA ran for every keyframe after the first, and none was discarded except across a loop
    # correction (the sync run of these frames closes one loop): what a lost BA would break.
    m = s.metrics["mapping"]
    assert m["ba_runs"] == s.n_keyframes - 1 and m["ba_discarded"] <= s.metrics["loops"]["loops_accepted"]
    if not track_during_ba:
        # The tracker waits for each keyframe's mapping (max_unmapped_keyframes 0), so it tracks on
        # the sync run's map: ATE 1.0019 x the sync run's in every run measured, also with local BA
        # or the listeners slowed at random; issue 13's bar is 5 %.
        assert abs(ate_c / ate_s - 1.0) < 0.05, (ate_c, ate_s)
    else:
        # The tracker goes on during BA, so its keyframe decisions depend on timing: up to 15.6 mm
        # (against 6.1) beside a CI run. The bound only catches a broken run.
        assert ate_c < max(4.0 * ate_s, 0.04), (ate_c, ate_s)


def test_worker_error_is_a_crash_with_one_line(tmp_path):
    """A keyframe listener that raises on the worker thread stops the run as crashed, with the error named."""
    p = Pipeline(_cfg(tmp_path, True, n_frames=40))

    def broken(kf, frame, depth):
        if kf.id == 2:
            raise ValueError("listener broke on keyframe 2")

    p.system.add_keyframe_listener(broken)
    with pytest.raises(WorkerError, match="listener broke on keyframe 2"):
        p.run(progress=False)
    m = json.loads((next(tmp_path.rglob("metrics.json"))).read_text())
    assert m["status"] == "crashed" and "listener broke on keyframe 2" in m["error"]
    assert len(read_tum(next(tmp_path.rglob("poses_tum.txt")))[0]) == m["frames"] > 0


def test_ctrl_c_in_concurrent_mode_maps_what_was_tracked(tmp_path):
    """Ctrl-C stops after the current frame; the queued keyframes are still mapped and written."""

    class _Interrupt:
        def start(self, camera, gt):
            pass

        def update(self, frame, result, depth, state):
            if frame.index == 25:
                raise KeyboardInterrupt

        def close(self):
            pass

    s = Pipeline(_cfg(tmp_path, True), viewer=_Interrupt()).run(progress=False)
    assert s.status == "interrupted" and s.n_frames == 26
    m = json.loads((s.run_dir / "metrics.json").read_text())
    c = m["concurrency"]
    assert c["done"] == c["submitted"] == m["keyframes"] and c["dropped"] == 0
    assert len(read_tum(s.run_dir / "poses_tum.txt")[0]) == 26
    assert np.load(s.run_dir / "map_points.npz")["xyz"].shape[0] > 0


def test_keyframe_worker_back_pressure_order_and_errors():
    w = KeyframeWorker("test", maxsize=1)
    gate, out = threading.Event(), []
    w.submit(gate.wait)
    w.submit(out.append, 1)
    t0 = time.perf_counter()
    threading.Timer(0.3, gate.set).start()
    w.submit(out.append, 2)  # the queue is full: waits for the gate
    assert time.perf_counter() - t0 > 0.2
    w.drain()
    assert out == [1, 2] and w.stats()["done"] == 3 and w.stats()["dropped"] == 0
    w.submit(lambda: 1 / 0)
    with pytest.raises(WorkerError, match="ZeroDivisionError"):
        w.drain()
    w.close()


def test_map_lock_released_lets_another_thread_in():
    lock, order = MapLock(), []

    def other():
        with lock:
            order.append("other")

    with lock:
        t = threading.Thread(target=other)
        t.start()
        time.sleep(0.05)
        assert order == []  # held: the other thread waits
        with lock.released():  # as during the BA solve in its process
            t.join(timeout=5)
        order.append("owner")
    assert order == ["other", "owner"] and lock.wait_ms > 0


def test_prefetcher_yields_in_order_and_raises_at_the_bad_index():
    got = []
    with pytest.raises(ValueError, match="frame 3"):
        for i, item, ms in Prefetcher(lambda i: i * 10 if i != 3 else (_ for _ in ()).throw(ValueError("frame 3")), range(6)):
            got.append((i, item))
    assert got == [(0, 0), (1, 10), (2, 20)]


def test_bundle_adjust_process_matches_in_process():
    """The child process solves the same problem to the same numbers as bundle_adjust here."""
    from test_bundle_adjustment import BASELINE as baseline, K, _perturb, _scene  # a small noisy window

    gt, pts, pb, rng = _scene()
    pb.poses = {k: (T if k == 0 else _perturb(T, rng, 1.0, 0.05)) for k, T in gt.items()}
    pb.points = pts + rng.normal(size=pts.shape) * 0.1
    cfg = BundleAdjustmentConfig(iterations=5)
    here = bundle_adjust(pb, K, baseline, cfg)
    proc = BundleAdjustProcess()
    try:
        there = proc.solve(pb, K, baseline, cfg)
    finally:
        proc.close()
    assert np.allclose(here.points, there.points, atol=1e-9)
    assert all(np.allclose(here.poses[k], there.poses[k], atol=1e-9) for k in here.poses)
    assert np.array_equal(here.inlier, there.inlier) and here.chi2_after < 0.5 * here.chi2_before
