"""Relative pose between two keyframes: descriptor matching, PnP and Sim(3) RANSAC, guided matching, ICP.

These are the geometric checks of loop closing. Notation: keyframe ``a`` is the one the pose maps
into, ``b`` the other; ``S_a_b`` (4, 4) float64 maps b-camera points into the a camera,
``p_a = s R p_b + t`` (s = 1 for a rigid ``T_a_b``). Points are metres in their camera frame,
pixels are undistorted.

kiss-icp (and open3d, the alternative) are imported lazily inside ``refine_icp`` only: this module
is imported by loop closing and must stay light.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from slam.features import hamming, select_matches
from slam.geometry import project
from slam.pose_optimizer import refine_pose

log = logging.getLogger(__name__)


def match_descriptors(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8, max_hamming: int = 64,
                      method: str = "lsh") -> tuple[np.ndarray, np.ndarray]:
    """One-to-one ORB matches with Lowe's ratio test.

    desc_a: (Na, 32) uint8, desc_b: (Nb, 32) uint8. method: "lsh" (FLANN locality-sensitive
    hashing, about twice as fast as brute force on 1500 x 1500 with as many good matches) or
    "bf" (exact brute force). Returns indices ia (M,), ib (M,) int64: each a-keypoint's nearest
    b-keypoint when it beats the second nearest by ``ratio`` and is within ``max_hamming``; a
    b-keypoint claimed twice keeps its closest a-keypoint.
    """
    empty = np.zeros(0, np.int64)
    if len(desc_a) < 2 or len(desc_b) < 2:
        return empty, empty
    if method == "lsh":
        matcher = cv2.FlannBasedMatcher(dict(algorithm=6, table_number=6, key_size=12, multi_probe_level=1), dict(checks=32))
    elif method == "bf":
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    else:
        raise ValueError(f"unknown matcher {method!r}; expected lsh or bf")
    knn = matcher.knnMatch(desc_a, desc_b, k=2)
    rows = [(m[0].queryIdx, m[0].trainIdx, m[0].distance) for m in knn
            if len(m) == 2 and m[0].distance <= max_hamming and m[0].distance < ratio * m[1].distance]
    if not rows:
        return empty, empty
    ia, ib, d = (np.array(c) for c in zip(*rows))
    order = np.lexsort((d, ib))
    ia, ib = ia[order], ib[order]
    first = np.ones(len(ib), bool)
    first[1:] = ib[1:] != ib[:-1]
    return ia[first].astype(np.int64), ib[first].astype(np.int64)


def transform_points(S_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Apply a similarity or rigid transform (4, 4) to points (N, 3) -> (N, 3)."""
    return p_b @ S_a_b[:3, :3].T + S_a_b[:3, 3]


def invert_similarity(S_a_b: np.ndarray) -> np.ndarray:
    """S_b_a (4, 4) of a similarity or rigid S_a_b (4, 4)."""
    s = float(np.cbrt(np.linalg.det(S_a_b[:3, :3])))
    R = S_a_b[:3, :3] / s
    out = np.eye(4)
    out[:3, :3] = R.T / s
    out[:3, 3] = -(R.T @ S_a_b[:3, 3]) / s
    return out


def reprojection_errors(S_a_b: np.ndarray, p_b: np.ndarray, uv_a: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel distance (N,) between b-points (N, 3) mapped into camera a and a-keypoints uv_a (N, 2); inf behind the camera."""
    uv, z = project(K, S_a_b, p_b)
    err = np.linalg.norm(uv - uv_a, axis=1)
    return np.where(z > 1e-6, err, np.inf)


def pnp_ransac(p_b: np.ndarray, uv_a: np.ndarray, K: np.ndarray, reproj_px: float, iterations: int) -> tuple[np.ndarray, np.ndarray] | None:
    """T_a_b from b-points (N, 3) seen at a-pixels (N, 2) by EPnP + RANSAC; (T (4, 4), inlier mask (N,)) or None."""
    if len(p_b) < 6:
        return None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        p_b.astype(np.float64), uv_a.astype(np.float64), K, None, iterationsCount=iterations,
        reprojectionError=reproj_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP,
    )
    if not ok or inl is None or len(inl) < 6:
        return None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    mask = np.zeros(len(p_b), bool)
    mask[inl.reshape(-1)] = True
    return T, mask


def umeyama_batch(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> np.ndarray:
    """Least-squares similarities dst ~ s R src + t for H point sets at once (Umeyama 1991).

    src, dst: (H, n, 3) float64. Returns (H, 4, 4) float64 ``[[s R, t], [0, 1]]`` (degenerate
    sets give some transform; callers judge them by their inliers).
    """
    mu_s, mu_d = src.mean(1, keepdims=True), dst.mean(1, keepdims=True)
    xs, xd = src - mu_s, dst - mu_d
    n = src.shape[1]
    cov = np.einsum("hni,hnj->hij", xd, xs) / n
    U, D, Vt = np.linalg.svd(cov)
    S = np.tile(np.eye(3), (len(src), 1, 1))
    S[np.linalg.det(U) * np.linalg.det(Vt) < 0, 2, 2] = -1.0
    R = U @ S @ Vt
    if with_scale:
        var = np.maximum((xs ** 2).sum((1, 2)) / n, 1e-12)
        s = np.einsum("hi,hii->h", D, S) / var
    else:
        s = np.ones(len(src))
    out = np.tile(np.eye(4), (len(src), 1, 1))
    out[:, :3, :3] = s[:, None, None] * R
    out[:, :3, 3] = mu_d[:, 0] - np.einsum("hij,hj->hi", out[:, :3, :3], mu_s[:, 0])
    return out


def sim3_ransac(p_b: np.ndarray, p_a: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray,
                thr_px: np.ndarray, iterations: int, with_scale: bool, rng: np.random.Generator,
                confidence: float = 0.999) -> tuple[np.ndarray, np.ndarray] | None:
    """S_a_b from 3D-3D matches by 3-point Umeyama hypotheses, judged by reprojection in both images.

    p_b, p_a: (N, 3) matched points in their own cameras; uv_a, uv_b: (N, 2) their pixels;
    thr_px: (N,) inlier threshold per match (scaled by the keypoint octave). A match is an
    inlier when it reprojects within its threshold in a (b-point mapped by S) and in b (a-point
    mapped by S^-1), like ORB-SLAM2's Sim3Solver. Hypotheses come in batches of 50 until the
    best consensus makes ``confidence`` or ``iterations`` is reached. Returns (S (4, 4), inlier
    mask (N,)) after a refit on the inliers, or None.
    """
    n = len(p_b)
    if n < 3:
        return None
    thr2 = np.asarray(thr_px, np.float64) ** 2

    def inliers(S: np.ndarray) -> np.ndarray:
        """(H, 4, 4) -> (H, N) bool."""
        A, t = S[:, :3, :3], S[:, None, :3, 3]
        s2 = np.cbrt(np.clip(np.linalg.det(A), 1e-12, None)) ** 2
        q = p_b[None] @ np.transpose(A, (0, 2, 1)) + t
        r = (p_a[None] - t) @ A / s2[:, None, None]  # (s R)^-1 (p - t) = R^T (p - t) / s
        ok = np.ones((len(S), n), bool)
        for pts, uv in ((q, uv_a), (r, uv_b)):
            z = pts[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = K[0, 0] * pts[..., 0] / z + K[0, 2] - uv[None, :, 0]
                v = K[1, 1] * pts[..., 1] / z + K[1, 2] - uv[None, :, 1]
            ok &= (z > 1e-6) & (u * u + v * v < thr2[None])
        return ok

    best_S, best_mask, best_n = None, None, 0
    done, needed = 0, iterations
    while done < needed:
        h = min(50, needed - done)
        idx = np.argsort(rng.random((h, n)), axis=1)[:, :3] if n <= 64 else rng.integers(0, n, (h, 3))
        idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])]
        done += h
        if len(idx) == 0:
            continue
        hyp = umeyama_batch(p_b[idx], p_a[idx], with_scale)
        hyp = hyp[np.all(np.isfinite(hyp), axis=(1, 2))]
        if len(hyp) == 0:
            continue
        inl = inliers(hyp)
        counts = inl.sum(1)
        k = int(np.argmax(counts))
        if counts[k] > best_n:
            best_S, best_mask, best_n = hyp[k], inl[k], int(counts[k])
            w3 = (best_n / n) ** 3
            if w3 >= 1.0:
                break
            needed = min(iterations, int(np.ceil(np.log(1.0 - confidence) / np.log(1.0 - w3))))
    if best_S is None or best_n < 3:
        return None
    S, mask = best_S, best_mask
    # Refit on the inliers twice (the consensus set may grow).
    for _ in range(2):
        S_new = umeyama_batch(p_b[mask][None], p_a[mask][None], with_scale)[0]
        m_new = inliers(S_new[None])[0]
        if m_new.sum() < mask.sum():
            break
        S, mask = S_new, m_new
    return S, mask


def guided_matches(S_a_b: np.ndarray, p_b: np.ndarray, desc_b: np.ndarray, uv_a: np.ndarray, desc_a: np.ndarray,
                   K: np.ndarray, width: int, height: int, radius_px: float, max_hamming: int, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Matches found by projecting b-points with S_a_b and searching a-keypoints within ``radius_px``.

    p_b: (Nb, 3) b-points (NaN rows skipped), desc_b (Nb, 32); uv_a (Na, 2), desc_a (Na, 32).
    Returns ia, ib (M,) int64, one-to-one, best Hamming distance with a ratio test among the
    candidates of each b-point.
    """
    empty = np.zeros(0, np.int64)
    valid = np.nonzero(np.all(np.isfinite(p_b), axis=1))[0]
    if len(valid) == 0 or len(uv_a) == 0:
        return empty, empty
    uv, z = project(K, S_a_b, p_b[valid])
    inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    valid, uv = valid[inside], uv[inside]
    if len(valid) == 0:
        return empty, empty
    pairs = cKDTree(uv).sparse_distance_matrix(cKDTree(uv_a), radius_px, output_type="ndarray")
    if len(pairs) == 0:
        return empty, empty
    pb, pa = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    dist = hamming(desc_b[valid[pb]], desc_a[pa])
    ib, ia = select_matches(pb, pa, dist, max_hamming, ratio)
    return ia, valid[ib]


def refine_similarity(S_a_b: np.ndarray, p_b: np.ndarray, uv_a: np.ndarray, K: np.ndarray, sigma_px: np.ndarray,
                      rounds: int = 3, iters: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Refine the rotation and translation of S_a_b on reprojection error in a, keeping its scale.

    p_b (N, 3), uv_a (N, 2), sigma_px (N,). Returns (S_a_b (4, 4), inlier mask (N,)) with
    ORB-SLAM2's chi-square test (``slam.pose_optimizer.refine_pose``).
    """
    A = S_a_b[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = A / s, S_a_b[:3, 3]
    T, inl = refine_pose(T, s * p_b, uv_a, np.zeros(len(p_b)), K, 0.0, sigma_px, rounds=rounds, iters=iters)
    out = T.copy()
    out[:3, :3] *= s
    return out, inl


@dataclass
class IcpResult:
    """T_a_b (4, 4) after ICP; fitness: fraction of b-points with an a-point within the correspondence distance; rmse_m of those."""

    T_a_b: np.ndarray
    fitness: float
    rmse_m: float


def refine_icp(points_b: np.ndarray, points_a: np.ndarray, T_a_b: np.ndarray, voxel_m: float,
               max_correspondence_m: float, backend: str = "kiss_icp") -> IcpResult:
    """Point-to-point ICP of cloud b (N, 3) onto cloud a (M, 3) from the initial T_a_b (4, 4).

    backend: "kiss_icp" (its voxel-hash map and robust registration, imported here) or "open3d".
    """
    points_b = np.ascontiguousarray(points_b, np.float64)
    points_a = np.ascontiguousarray(points_a, np.float64)
    if backend == "kiss_icp":
        from kiss_icp.mapping import VoxelHashMap
        from kiss_icp.registration import Registration

        local_map = VoxelHashMap(voxel_size=voxel_m, max_distance=1e6, max_points_per_voxel=20)
        local_map.add_points(points_a)
        reg = Registration(max_num_iterations=100, convergence_criterion=1e-4, max_num_threads=1)
        T = reg.align_points_to_map(points_b, local_map, np.asarray(T_a_b, np.float64), max_correspondence_m, max_correspondence_m / 3.0)
    elif backend == "open3d":
        import open3d as o3d

        pb, pa = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
        pb.points, pa.points = o3d.utility.Vector3dVector(points_b), o3d.utility.Vector3dVector(points_a)
        res = o3d.pipelines.registration.registration_icp(
            pb, pa, max_correspondence_m, np.asarray(T_a_b, np.float64),
            o3d.pipelines.registration.TransformationEstimationPointToPoint())
        T = np.asarray(res.transformation)
    else:
        raise ValueError(f"unknown ICP backend {backend!r}; expected kiss_icp or open3d")
    d, _ = cKDTree(points_a).query(transform_points(np.asarray(T), points_b), distance_upper_bound=max_correspondence_m)
    close = np.isfinite(d)
    fitness = float(close.mean()) if len(d) else 0.0
    rmse = float(np.sqrt(np.mean(d[close] ** 2))) if close.any() else float("inf")
    return IcpResult(np.asarray(T, np.float64), fitness, rmse)


def depth_cloud(depth_m: np.ndarray, K: np.ndarray, stride: int, voxel_m: float, max_depth_m: float) -> np.ndarray:
    """A sparse camera-frame cloud (N, 3) float32 of a depth map (H, W) float32 metres: every ``stride``-th pixel, one point per voxel."""
    d = depth_m[::stride, ::stride].astype(np.float64)
    v, u = np.nonzero((d > 0) & (d <= max_depth_m))
    z = d[v, u]
    u, v = u * stride, v * stride
    p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    if len(p) and voxel_m > 0:
        _, first = np.unique(np.floor(p / voxel_m).astype(np.int64), axis=0, return_index=True)
        p = p[np.sort(first)]
    return p.astype(np.float32)
