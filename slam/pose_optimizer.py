"""Motion-only pose refinement on reprojection error, the way ORB-SLAM2 refines a tracked pose.

Each matched map point gives a monocular residual (u, v); where the keypoint has a depth, a third
"virtual right image" residual u_R = u - bf / z (ORB-SLAM2's RGB-D/stereo edge) also constrains the
depth of the camera along its axis. Gauss-Newton with Huber weights; after each round, points
whose chi-square exceeds the 95 % threshold (5.991 for 2 dof, 7.815 for 3 dof) become outliers
for the next round and may come back, as in ORB-SLAM2's ``PoseOptimization``.
"""

from __future__ import annotations

import numpy as np

from slam.geometry import transform

_CHI2_MONO, _CHI2_STEREO = 5.991, 7.815


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """se(3) vector (rho, phi) -> 4x4 transform (first-order-exact translation via V matrix)."""
    rho, phi = xi[:3], xi[3:]
    th = np.linalg.norm(phi)
    W = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if th < 1e-10:
        R, V = np.eye(3) + W, np.eye(3) + 0.5 * W
    else:
        a, b = np.sin(th) / th, (1 - np.cos(th)) / th ** 2
        R = np.eye(3) + a * W + b * W @ W
        V = np.eye(3) + b * W + (1 - a) / th ** 2 * W @ W
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ rho
    return T


def refine_pose(T_cam_world: np.ndarray, xyz_world: np.ndarray, uv: np.ndarray, depth_m: np.ndarray,
                K: np.ndarray, bf: float, sigma_px: float | np.ndarray = 1.0, rounds: int = 3, iters: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Refine a camera pose on the reprojection of known 3D points.

    T_cam_world: (4, 4) float64 initial pose. xyz_world: (N, 3) float64 metres, world frame.
    uv: (N, 2) float64 undistorted pixels. depth_m: (N,) measured keypoint depth (0 = none).
    bf: focal length x baseline in pixel-metres for the virtual right residual (0 disables it).
    sigma_px: keypoint position noise, scalar or (N,) (ORB-SLAM2: scale_factor ** octave).
    Returns (refined T_cam_world, inlier mask (N,) bool).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n = len(xyz_world)
    stereo = (depth_m > 0) & (bf > 0)
    ur_meas = np.where(stereo, uv[:, 0] - bf / np.where(depth_m > 0, depth_m, 1.0), 0.0)
    inlier = np.ones(n, bool)
    T = T_cam_world.copy()
    inv_s2_all = np.broadcast_to(1.0 / np.asarray(sigma_px, np.float64) ** 2, (n,))
    for r in range(rounds):
        # This round's inliers, gathered once.
        idx = np.flatnonzero(inlier)
        xyz_r, um_r, vm_r, st_r, ur_r, is_r = (a[idx] for a in (xyz_world, uv[:, 0], uv[:, 1], stereo, ur_meas, inv_s2_all))
        delta_r = np.where(st_r, np.sqrt(_CHI2_STEREO), np.sqrt(_CHI2_MONO))
        for _ in range(iters):
            p = transform(T, xyz_r)
            zs = p[:, 2]
            ok = zs > 1e-3
            if np.count_nonzero(ok) < 4:
                return T, inlier & (transform(T, xyz_world)[:, 2] > 1e-3)
            um, vm, st, ur, inv_s2, delta = um_r, vm_r, st_r, ur_r, is_r, delta_r
            if not ok.all():
                p, zs, um, vm, st, ur, inv_s2, delta = (a[ok] for a in (p, zs, um, vm, st, ur, inv_s2, delta))
            iz, iz2 = 1.0 / zs, 1.0 / zs ** 2
            u = fx * p[:, 0] * iz + cx
            v = fy * p[:, 1] * iz + cy
            e = np.stack([u - um, v - vm, np.where(st, u - bf * iz - ur, 0.0)], 1)
            Jp = np.zeros((len(p), 3, 3))
            Jp[:, 0, 0], Jp[:, 0, 2] = fx * iz, -fx * p[:, 0] * iz2
            Jp[:, 1, 1], Jp[:, 1, 2] = fy * iz, -fy * p[:, 1] * iz2
            Jp[:, 2] = Jp[:, 0]
            Jp[:, 2, 2] += bf * iz2
            Jp[~st, 2] = 0.0
            # d(p) / d(xi) = [I | -[p]x] (left perturbation), built in place; one batched product.
            M = np.zeros((len(p), 3, 6))
            M[:, 0, 0] = M[:, 1, 1] = M[:, 2, 2] = 1.0
            M[:, 0, 4], M[:, 0, 5], M[:, 1, 3] = p[:, 2], -p[:, 1], -p[:, 2]
            M[:, 1, 5], M[:, 2, 3], M[:, 2, 4] = p[:, 0], p[:, 1], -p[:, 0]
            J = Jp @ M
            # Huber weight on the whitened residual norm (ORB-SLAM2: delta = sqrt(chi2 threshold)).
            chi2 = np.sum(e ** 2, 1) * inv_s2
            rn = np.sqrt(chi2)
            w = np.where(rn <= delta, 1.0, delta / np.maximum(rn, 1e-12)) * inv_s2
            Jf = J.reshape(-1, 6)
            Jw = Jf * np.repeat(w, 3)[:, None]
            H = Jw.T @ Jf
            g = Jw.T @ e.reshape(-1)
            try:
                dx = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
            except np.linalg.LinAlgError:
                break
            T = _exp_se3(dx) @ T
            if np.linalg.norm(dx) < 1e-6:
                break
        # Re-classify every point (outliers can return) with the chi-square test.
        p = transform(T, xyz_world)
        z = np.maximum(p[:, 2], 1e-6)
        u, v = fx * p[:, 0] / z + cx, fy * p[:, 1] / z + cy
        chi2 = ((u - uv[:, 0]) ** 2 + (v - uv[:, 1]) ** 2 + np.where(stereo, (u - bf / z - ur_meas) ** 2, 0.0)) * inv_s2_all
        inlier = (p[:, 2] > 1e-3) & (chi2 < np.where(stereo, _CHI2_STEREO, _CHI2_MONO))
    return T, inlier
