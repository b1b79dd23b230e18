"""The pose graph: conversions, ISAM2 and LM solves, loop pruning, Sim(3), g2o I/O, KITTI simulations.

The KITTI tests use the real ground-truth poses of sequences 00, 05, 06 and 07 with simulated
sensing (noise stated in ``simulate_kitti``): drifting odometry, true loops between keyframes
within 5 m of each other and at least 300 frames apart, and 10 % false loops between far-apart
keyframes, fed online (loops arrive with their later keyframe; the graph re-solves every 10
keyframes when loops arrived).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np
import pytest

from slam.datasets.kitti import read_kitti_poses
from slam.errors import PoseGraphError
from slam.metrics import ate, kitti_drift
from slam.pose_graph import (
    PoseGraph, PoseGraphConfig, from_gtsam, inv_sim, read_g2o, rigid, similarity, to_gtsam, write_g2o,
)

KITTI_STRIDE = 10          # every 10th frame is a keyframe (~8 m apart on 00)
MIN_LOOP_GAP_FRAMES = 300
LOOP_RADIUS_M = 5.0
ODOM_ROT_DEG_PER_M = 0.01
ODOM_TRANS_FRACTION = 0.01
ODOM_CORRELATION_M = 400.0
SCALE_DRIFT_PER_STEP = 0.005
LOOP_SIGMA_ROT_RAD = math.radians(0.3)
LOOP_SIGMA_TRANS_M = 0.05
LOOP_SIGMA_SCALE = 0.01
FALSE_LOOP_FRACTION = 0.1
FALSE_LOOP_MIN_DIST_M = 50.0
SOLVE_EVERY_KFS = 10


def exp_pose(xi: np.ndarray) -> np.ndarray:
    """Pose3 exponential of (rot (3) rad, trans (3) m) -> 4x4."""
    return np.asarray(gtsam.Pose3.Expmap(np.asarray(xi, np.float64)).matrix())


def random_pose(rng: np.random.Generator, rot_rad: float = 0.5, trans_m: float = 1.0) -> np.ndarray:
    return exp_pose(np.r_[rng.normal(0, rot_rad, 3), rng.normal(0, trans_m, 3)])


# ----------------------------------------------------------------- KITTI simulation


@dataclass
class KittiSim:
    """Simulated sensing on real KITTI GT poses. odometry[k]: (S_k_k+1 (4, 4), sigmas (d,)); loops: (i, j, S_i_j, is_true)."""

    sequence: str
    mode: str
    gt: np.ndarray
    scale: np.ndarray
    odometry: list[tuple[np.ndarray, np.ndarray]]
    true_loops: list[tuple[int, int, np.ndarray, bool]]
    false_loops: list[tuple[int, int, np.ndarray, bool]]
    loop_sigmas: list[float]

    def odometry_chain(self) -> np.ndarray:
        T = [self.gt[0]]
        for S, _ in self.odometry:
            T.append(T[-1] @ S)
        return np.array([rigid(t) for t in T])


def simulate_kitti(poses_file: Path, sequence: str, mode: str, seed: int = 0) -> KittiSim:
    """Drifting odometry, true and false loops on the GT poses of one sequence (keyframes every 10th frame).

    Odometry noise per keyframe step of length d: rotation 0.01 deg/m * d and translation 1 % of d
    (standard deviations, each axis, right-multiplied in the tangent space), temporally correlated
    as a first-order Gauss-Markov process with a 400 m correlation length (VO errors persist over
    a stretch of road: the same scene, the same depth bias); this gives KITTI devkit drift of
    about 2-3 % and 0.01 deg/m, the range of visual odometry without loop closing. The graph gets
    the white-noise sigmas equivalent over long stretches (std * sqrt((1 + phi) / (1 - phi))).
    Sim(3): the odometry also drifts in scale, a log-scale random walk of 0.5 % per step that it
    does not see (it reports scale 1). True loops: the nearest earlier keyframe within 5 m and at
    least 300 frames back, measured with 0.3 deg / 5 cm (and 1 % scale) noise. False loops (10 %
    of the true ones): keyframes at least 50 m apart claimed to be at the same place (a random
    small relative pose).
    """
    rng = np.random.default_rng(seed)
    gt = read_kitti_poses(poses_file)[::KITTI_STRIDE]
    n = len(gt)
    sim3 = mode == "sim3"
    log_a = np.zeros(n)
    if sim3:
        log_a[1:] = np.cumsum(rng.normal(0.0, SCALE_DRIFT_PER_STEP, n - 1))
    a = np.exp(log_a)
    odometry = []
    z = rng.normal(size=6)
    for k in range(n - 1):
        rel = np.linalg.inv(gt[k]) @ gt[k + 1]
        d = float(np.linalg.norm(rel[:3, 3]))
        phi = math.exp(-d / ODOM_CORRELATION_M)
        z = phi * z + math.sqrt(1.0 - phi * phi) * rng.normal(size=6)
        sr, st = math.radians(ODOM_ROT_DEG_PER_M) * d, ODOM_TRANS_FRACTION * d
        S = rel @ exp_pose(np.r_[sr * z[:3], st * z[3:]])
        S[:3, 3] *= a[k]
        inflate = math.sqrt((1.0 + phi) / max(1.0 - phi, 1e-12))
        sig = [max(inflate * sr, 1e-4)] * 3 + [max(inflate * st, 0.01) * a[k]] * 3
        odometry.append((S, np.array(sig + ([SCALE_DRIFT_PER_STEP] if sim3 else []))))

    pos = gt[:, :3, 3]
    gap = MIN_LOOP_GAP_FRAMES // KITTI_STRIDE
    true_loops = []
    for j in range(gap, n):
        d = np.linalg.norm(pos[: j - gap + 1] - pos[j], axis=1)
        i = int(np.argmin(d))
        if d[i] <= LOOP_RADIUS_M:
            S = np.linalg.inv(gt[i]) @ gt[j] @ exp_pose(np.r_[rng.normal(0, LOOP_SIGMA_ROT_RAD, 3), rng.normal(0, LOOP_SIGMA_TRANS_M, 3)])
            S[:3, 3] *= a[i]
            if sim3:
                S[:3, :3] *= a[i] / a[j] * math.exp(rng.normal(0, LOOP_SIGMA_SCALE))
            true_loops.append((i, j, S, True))
    false_loops = []
    while len(false_loops) < max(1, round(FALSE_LOOP_FRACTION * len(true_loops))):
        j = int(rng.integers(gap, n))
        i = int(rng.integers(0, j - gap + 1))
        if np.linalg.norm(pos[i] - pos[j]) >= FALSE_LOOP_MIN_DIST_M:
            false_loops.append((i, j, exp_pose(np.r_[rng.normal(0, 0.1, 3), rng.normal(0, 1.0, 3)]), False))
    loop_sigmas = [LOOP_SIGMA_ROT_RAD] * 3 + [LOOP_SIGMA_TRANS_M] * 3 + ([LOOP_SIGMA_SCALE] if sim3 else [])
    return KittiSim(sequence, mode, gt, a, odometry, true_loops, false_loops, loop_sigmas)


@dataclass
class OnlineRun:
    poses: np.ndarray
    graph: PoseGraph
    total_s: float
    solve_ms: list[float] = field(default_factory=list)

    def kept(self, truth: bool) -> int:
        return sum(1 for e in self.graph.loops if e.active and e.truth == truth)

    def pruned(self, truth: bool) -> int:
        return sum(1 for e in self.graph.loops if not e.active and e.truth == truth)


def run_online(sim: KittiSim, loops: list) -> OnlineRun:
    """Keyframes one by one (ISAM2); loops join with their later keyframe; a re-solve every 10 keyframes."""
    g = PoseGraph(PoseGraphConfig(mode=sim.mode))
    pending = sorted(loops, key=lambda l: l[1])
    run = OnlineRun(np.zeros(0), g, 0.0)
    t0 = time.perf_counter()
    g.add_keyframe(0, sim.gt[0])
    n = len(sim.gt)
    for k in range(1, n):
        S, sig = sim.odometry[k - 1]
        g.add_keyframe(k, np.eye(4), T_prev_kf=S, sigmas=sig)
        if k % SOLVE_EVERY_KFS and k != n - 1:
            continue
        added = False
        while pending and pending[0][1] <= k:
            i, j, S_ij, truth = pending.pop(0)
            g.add_loop(i, j, S_ij, sigmas=sim.loop_sigmas, optimize=False).truth = truth
            added = True
        if added:
            run.solve_ms.append(g.optimize().time_ms)
    run.total_s = time.perf_counter() - t0
    P = g.poses()
    run.poses = np.array([P[k] for k in range(n)])
    return run


@pytest.fixture(scope="module")
def kitti_gt(shared_data) -> Path:
    d = shared_data / "kitti_odometry_gt" / "poses"
    if not (d / "00.txt").exists():
        pytest.skip(f"KITTI ground-truth poses not found at {d}")
    return d


_RESULTS: dict = {}


def kitti_result(kitti_gt: Path, seq: str, mode: str) -> dict:
    """Simulate once per (sequence, mode), run with true loops only and with the false ones, print the figures."""
    key = (seq, mode)
    if key not in _RESULTS:
        sim = simulate_kitti(kitti_gt / f"{seq}.txt", seq, mode)
        align = "sim3" if mode == "sim3" else "se3"
        chain = sim.odometry_chain()
        true_only = run_online(sim, sim.true_loops)
        with_false = run_online(sim, sim.true_loops + sim.false_loops)
        drift = kitti_drift(chain, sim.gt)
        r = {
            "sim": sim, "true_only": true_only, "with_false": with_false,
            "ate_odom": ate(chain, sim.gt, align)["rmse"],
            "ate_true": ate(true_only.poses, sim.gt, align)["rmse"],
            "ate_false": ate(with_false.poses, sim.gt, align)["rmse"],
        }
        print(f"\nKITTI {seq} {mode}: {len(sim.gt)} keyframes, {len(sim.true_loops)} true + {len(sim.false_loops)} false loops; "
              f"odometry drift {drift['t_rel_percent']:.2f} % {drift['r_rel_deg_per_100m'] / 100:.4f} deg/m; "
              f"ATE ({align}) odometry {r['ate_odom']:.2f} m, true loops {r['ate_true']:.2f} m, "
              f"with false {r['ate_false']:.2f} m (x{r['ate_odom'] / r['ate_false']:.1f}); "
              f"false kept {with_false.kept(False)}, true pruned {with_false.pruned(True)}; "
              f"{len(with_false.solve_ms)} solves, max {max(with_false.solve_ms):.0f} ms, "
              f"mean {np.mean(with_false.solve_ms):.0f} ms, run {with_false.total_s:.2f} s")
        _RESULTS[key] = r
    return _RESULTS[key]


KITTI_CASES = [(s, m) for m in ("se3", "sim3") for s in ("00", "05", "06", "07")]


@pytest.mark.parametrize("seq,mode", KITTI_CASES)
def test_kitti_loops_cut_the_drift(kitti_gt, seq, mode):
    r = kitti_result(kitti_gt, seq, mode)
    assert r["ate_true"] < 0.8 * r["ate_odom"]
    if seq in ("00", "05"):
        # Sequences that revisit places many times.
        assert r["ate_false"] * 5.0 <= r["ate_odom"], f"ATE {r['ate_odom']:.2f} -> {r['ate_false']:.2f} m"
    assert r["ate_false"] < r["ate_odom"]


@pytest.mark.parametrize("seq,mode", KITTI_CASES)
def test_kitti_false_loops_are_pruned_without_effect(kitti_gt, seq, mode):
    r = kitti_result(kitti_gt, seq, mode)
    run = r["with_false"]
    assert run.kept(False) == 0
    assert run.pruned(False) == len(r["sim"].false_loops)
    assert run.pruned(True) <= 0.05 * len(r["sim"].true_loops)
    assert abs(r["ate_false"] - r["ate_true"]) <= 0.1 * r["ate_true"]
    for e in run.graph.loops:
        if not e.truth:
            assert e.pruned_reason


def test_kitti_sim3_recovers_the_scale_drift(kitti_gt):
    r = kitti_result(kitti_gt, "00", "sim3")
    sim, g = r["sim"], r["with_false"].graph
    s = g.scales()
    # The keyframe coordinates are a_k times metric, so the world scale of keyframe k should be 1 / a_k.
    err_opt = np.array([math.log(s[k] * sim.scale[k]) for k in range(len(sim.gt))])
    err_odom = np.log(sim.scale)
    assert np.sqrt(np.mean(err_opt ** 2)) < 0.5 * np.sqrt(np.mean(err_odom ** 2))


# ----------------------------------------------------------------- small graphs


def square_loop(n_side: int = 10, step_m: float = 1.0) -> np.ndarray:
    """(4 n_side, 4, 4) GT poses driving around a square, turning 90 deg at the corners."""
    poses, T = [], np.eye(4)
    turn = exp_pose([0, math.pi / 2, 0, 0, 0, 0])
    fwd = exp_pose([0, 0, 0, 0, 0, step_m])
    for k in range(4 * n_side):
        poses.append(T.copy())
        T = T @ fwd
        if (k + 1) % n_side == 0:
            T = T @ turn
    return np.array(poses)


def noisy_chain(gt: np.ndarray, rng, rot=0.01, trans=0.02):
    meas = [np.linalg.inv(gt[k]) @ gt[k + 1] @ exp_pose(np.r_[rng.normal(0, rot, 3), rng.normal(0, trans, 3)])
            for k in range(len(gt) - 1)]
    return meas


def test_conversions_round_trip_both_modes():
    rng = np.random.default_rng(1)
    T = random_pose(rng)
    assert np.allclose(from_gtsam(to_gtsam(T, "se3")), T)
    S = similarity(T, 1.7)
    assert np.allclose(from_gtsam(to_gtsam(S, "sim3")), S)
    assert np.allclose(inv_sim(S) @ S, np.eye(4))
    # Composition and between agree with 4x4 products.
    S2 = similarity(random_pose(rng), 0.6)
    g1, g2 = to_gtsam(S, "sim3"), to_gtsam(S2, "sim3")
    assert np.allclose(from_gtsam(g1.compose(g2)), S @ S2)
    assert np.allclose(from_gtsam(g1.between(g2)), inv_sim(S) @ S2)
    assert np.allclose(rigid(S), T)
    p = np.array([0.3, -1.0, 2.0])
    assert np.allclose(np.asarray(g1.transformFrom(p)), S[:3, :3] @ p + S[:3, 3])


def test_odometry_only_graph_is_the_chained_odometry():
    rng = np.random.default_rng(2)
    gt = square_loop()
    meas = noisy_chain(gt, rng)
    g = PoseGraph()
    g.add_keyframe(0, gt[0])
    chain = [gt[0]]
    for k, m in enumerate(meas, 1):
        est = g.add_keyframe(k, np.eye(4), T_prev_kf=m)
        chain.append(chain[-1] @ m)
        assert np.allclose(est, chain[-1], atol=1e-6)
    P = g.poses()
    assert np.allclose(np.array([P[k] for k in range(len(gt))]), np.array(chain), atol=1e-6)
    # T_prev_kf omitted: the measurement is taken from the estimate and the given pose.
    g.add_keyframe(100, chain[-1] @ meas[0])
    assert np.allclose(g.poses()[100], chain[-1] @ meas[0], atol=1e-6)
    with pytest.raises(PoseGraphError, match="already"):
        g.add_keyframe(100, np.eye(4))
    with pytest.raises(PoseGraphError, match="not in the graph"):
        g.add_loop(0, 555, np.eye(4))


@pytest.mark.parametrize("kernel", ["cauchy", "huber"])
def test_one_true_loop_closes_the_square_and_a_false_one_is_pruned(kernel, caplog):
    rng = np.random.default_rng(3)
    gt = square_loop()
    n = len(gt)
    meas = [np.linalg.inv(gt[k]) @ gt[k + 1] @ exp_pose([0, 0.004, 0, 0, 0, 0.01]) for k in range(n - 1)]  # biased yaw
    cfg = PoseGraphConfig(robust_kernel=kernel, odom_sigma_rot_rad=0.01, odom_sigma_trans_m=0.03)
    g = PoseGraph(cfg)
    g.add_keyframe(0, gt[0])
    for k, m in enumerate(meas, 1):
        g.add_keyframe(k, np.eye(4), T_prev_kf=m)
    P0 = np.array([g.poses()[k] for k in range(n)])
    loop = g.add_loop(0, n - 1, np.linalg.inv(gt[0]) @ gt[n - 1])
    P1 = np.array([g.poses()[k] for k in range(n)])
    assert loop.active and loop.chi2 < cfg.loop_chi2_threshold
    assert ate(P1, gt, "none")["rmse"] < 0.25 * ate(P0, gt, "none")["rmse"]
    assert g.last_result.error_after < g.last_result.error_before
    # A false loop claims the far corner is at the start: pruned, logged, the estimate unchanged.
    with caplog.at_level(logging.INFO, logger="slam.pose_graph"):
        bad = g.add_loop(0, n // 2, random_pose(rng, 0.05, 0.3))
    assert not bad.active and "chi2" in bad.pruned_reason and "pruned loop" in caplog.text
    P2 = np.array([g.poses()[k] for k in range(n)])
    assert np.abs(P2 - P1).max() < 1e-3
    assert loop.active and g.active_loops == [loop]


def test_sim3_loop_corrects_scale_drift():
    gt = square_loop()
    n = len(gt)
    # Each step the odometry sees the world 1 % larger, but reports scale 1.
    a = 1.01 ** np.arange(n)
    g = PoseGraph(PoseGraphConfig(mode="sim3", odom_sigma_scale=0.03))
    g.add_keyframe(0, gt[0])
    for k in range(n - 1):
        S = np.linalg.inv(gt[k]) @ gt[k + 1]
        S[:3, 3] *= a[k]
        g.add_keyframe(k + 1, np.eye(4), T_prev_kf=S)
    P0 = np.array([g.poses()[k] for k in range(n)])
    S_loop = np.linalg.inv(gt[0]) @ gt[n - 1]
    S_loop[:3, 3] *= a[0]
    S_loop[:3, :3] *= a[0] / a[n - 1]
    loop = g.add_loop(0, n - 1, S_loop)
    assert loop.active
    P1 = np.array([g.poses()[k] for k in range(n)])
    s = g.scales()
    assert ate(P1, gt, "none")["rmse"] < 0.2 * ate(P0, gt, "none")["rmse"]
    assert abs(s[n - 1] * a[n - 1] - 1.0) < 0.1 and s[0] == pytest.approx(1.0, abs=1e-3)
    with pytest.raises(PoseGraphError, match="sim3"):
        g.write_g2o("/nonexistent/x.g2o")


def test_isam2_keeps_up_after_a_loop():
    rng = np.random.default_rng(4)
    gt = square_loop(12)
    n = len(gt)
    meas = noisy_chain(gt, rng, 0.003, 0.01)
    g = PoseGraph()
    g.add_keyframe(0, gt[0])
    half = n - 5
    for k in range(1, half):
        g.add_keyframe(k, np.eye(4), T_prev_kf=meas[k - 1])
    g.add_loop(0, half - 1, np.linalg.inv(gt[0]) @ gt[half - 1])
    for k in range(half, n):
        g.add_keyframe(k, np.eye(4), T_prev_kf=meas[k - 1])
    # The incremental estimate equals a batch solve of the same graph.
    inc = g.poses()
    g.optimize()
    batch = g.poses()
    assert max(np.abs(inc[k] - batch[k]).max() for k in inc) < 1e-4


# ----------------------------------------------------------------- g2o

RTABMAP_GRAPHS = {
    "2loops_workspace_3IT_gt.g2o": (127, 466),
    "stereo_20Hz_gt.g2o": (105, 150),
    "loop_3it_gps_gt.g2o": (312, 0),
    "robust_graph_optimization_stereo_gt.g2o": (111, 0),
}


@pytest.fixture(scope="module")
def rtabmap_dir(shared_data) -> Path:
    d = shared_data / "rtabmap_pose_graphs_g2o"
    if not d.is_dir():
        pytest.skip(f"RTAB-Map g2o graphs not found at {d}")
    return d


def test_g2o_information_order_matches_gtsam_reader(tmp_path):
    # One edge whose information couples tx with ry: g2o entry (0, 4), GTSAM entry (tx=3, ry=1).
    upper = np.zeros((6, 6))
    upper[np.diag_indices(6)] = [10, 11, 12, 13, 14, 15]
    upper[0, 4] = 0.5
    vals = " ".join(str(v) for v in upper[np.triu_indices(6)])
    f = tmp_path / "one.g2o"
    f.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 7 1 0 0 0 0 0 1\n"
                 f"EDGE_SE3:QUAT 0 7 1 0 0 0 0 0 1 {vals}\n")
    info = read_g2o(f).edges[0].information
    assert np.allclose(np.diag(info), [13, 14, 15, 10, 11, 12])
    assert info[1, 3] == info[3, 1] == 0.5 and np.count_nonzero(info) == 8
    graph, _ = gtsam.readG2o(str(f), True)
    R = graph.at(0).noiseModel().R()
    assert np.allclose(R.T @ R, info)
    # And back: writing restores g2o's order.
    write_g2o(tmp_path / "back.g2o", read_g2o(f).vertices, [(0, 7, np.eye(4), info)])
    line = (tmp_path / "back.g2o").read_text().splitlines()[-1].split()
    assert np.allclose([float(v) for v in line[10:]], upper[np.triu_indices(6)])


def test_g2o_errors_name_the_line(tmp_path):
    f = tmp_path / "bad.g2o"
    f.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 1 0\n")
    with pytest.raises(PoseGraphError, match=r"bad.g2o:2"):
        read_g2o(f)
    f.write_text("VERTEX_SE2 0 0 0 0\n")
    with pytest.raises(PoseGraphError, match="unsupported tag"):
        read_g2o(f)
    with pytest.raises(PoseGraphError, match="cannot read"):
        read_g2o(tmp_path / "missing.g2o")


@pytest.mark.parametrize("name", sorted(RTABMAP_GRAPHS))
def test_rtabmap_graph_round_trip_and_optimise(rtabmap_dir, tmp_path, name):
    path = rtabmap_dir / name
    n_vertices, n_edges = RTABMAP_GRAPHS[name]
    data = read_g2o(path)
    assert len(data.vertices) == n_vertices and len(data.edges) == n_edges
    if n_edges:
        # Our parser agrees with GTSAM's reader on every edge's measurement and information.
        graph, values = gtsam.readG2o(str(path), True)
        gt_edges = {(f.keys()[0], f.keys()[1]): f for f in (graph.at(i) for i in range(graph.size())) if len(f.keys()) == 2}
        for e in data.edges:
            f = gt_edges[(e.i, e.j)]
            R = f.noiseModel().R() if hasattr(f.noiseModel(), "R") else None
            assert np.allclose(np.asarray(f.measured().matrix()), e.T_i_j, atol=1e-6)
            assert np.allclose(R.T @ R, e.information, rtol=1e-6, atol=1e-6)

    # Round trip without optimisation reproduces poses and edges.
    g = PoseGraph.from_g2o(path)
    g.write_g2o(tmp_path / "rt.g2o")
    back = read_g2o(tmp_path / "rt.g2o")
    assert sorted(back.vertices) == sorted(data.vertices)
    for k, T in data.vertices.items():
        assert np.allclose(back.vertices[k], T, atol=2e-6)
    assert [(e.i, e.j) for e in back.edges] == [(e.i, e.j) for e in data.edges]
    for a, b in zip(back.edges, data.edges):
        assert np.allclose(a.T_i_j, b.T_i_j, atol=2e-6)
        assert np.allclose(a.information, b.information, rtol=1e-5, atol=1e-5)

    # Optimise: with plain Gaussian loops the result is GTSAM's own LM on gtsam.readG2o's graph.
    err0 = g.error()
    t0 = time.perf_counter()
    res = g.optimize()
    dt = time.perf_counter() - t0
    P = g.poses()
    moved = np.array([np.linalg.norm(P[k][:3, 3] - T[:3, 3]) for k, T in data.vertices.items()])
    print(f"\n{name}: {n_vertices} vertices, {n_edges} edges ({len(g.loops)} loops), error {err0:.4g} -> "
          f"{res.error_after:.4g}, {res.iterations} LM iterations, {len(res.pruned)} loops pruned, "
          f"moved median {np.median(moved):.3f} max {moved.max():.3f} m, {dt * 1000:.0f} ms")
    assert res.error_after <= err0 + 1e-9
    assert len(res.pruned) <= 0.05 * max(1, len(g.loops))
    extent = np.ptp(np.array([T[:3, 3] for T in data.vertices.values()]), axis=0).max()
    assert moved.max() < 0.1 * extent
    if n_edges:
        plain = PoseGraph.from_g2o(path, PoseGraphConfig(robust_kernel="none", prune_loops=False))
        plain.optimize()
        k0 = min(data.vertices)
        graph.add(gtsam.PriorFactorPose3(k0, values.atPose3(k0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        ref = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
        Q = plain.poses()
        assert max(np.abs(Q[k] - ref.atPose3(k).matrix()).max() for k in Q) < 1e-3
    g.write_g2o(tmp_path / "opt.g2o")
    again = read_g2o(tmp_path / "opt.g2o")
    assert len(again.vertices) == n_vertices
    assert max(np.abs(again.vertices[k] - P[k]).max() for k in P) < 1e-5


def test_backend_benchmark_runs_small():
    from app.bench_backend import bench_graph

    r = bench_graph(n_keyframes=1200, n_loops=5)
    assert r["keyframes"] == 1200 and r["loops"] == 6 and r["loops_pruned"] == 0
    assert all(np.isfinite(r[k]) for k in ("isam_ms_per_keyframe", "loops_solve_ms", "one_loop_ms"))


def test_state_round_trip_keeps_loops_and_goes_on():
    """``state`` / ``from_state`` (a saved map): same estimate, same loops (pruned ones stay pruned), and the
    rebuilt graph takes new keyframes and loops."""
    rng = np.random.default_rng(3)
    g = PoseGraph(PoseGraphConfig())
    T = np.eye(4)
    for k in range(12):
        step = np.eye(4)
        step[:3, 3] = [0.5, 0.0, 0.02 * rng.standard_normal()]
        g.add_keyframe(k, T @ step if k else T, T_prev_kf=None if k == 0 else step)
        T = T @ step if k else T
    good = np.linalg.inv(g.similarity(1)) @ g.similarity(10)
    g.add_loop(1, 10, good)
    bad = good.copy()
    bad[:3, 3] += [3.0, 0.0, 0.0]
    g.add_loop(2, 11, bad)
    assert [e.active for e in g.loops] == [True, False]
    h = PoseGraph.from_state(g.state(), PoseGraphConfig())
    assert h.keyframe_ids == g.keyframe_ids and [e.active for e in h.loops] == [True, False]
    for k in g.keyframe_ids:
        np.testing.assert_allclose(h.similarity(k), g.similarity(k), atol=1e-9)
    h.add_keyframe(12, h.similarity(11), T_prev_kf=np.eye(4))
    e = h.add_loop(0, 12, np.linalg.inv(h.similarity(0)) @ h.similarity(12))
    assert e.active and len(h) == 13
