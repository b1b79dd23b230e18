"""``semslam bench stereo``: how exact the stereo depth is, and how its scale agrees with the GT poses.

Two measurements on a KITTI stereo sequence, for both matchers (dense SGBM as the KITTI stereo
preset runs it, and the sparse ORB-SLAM2 matcher of ``slam.stereo_sparse``):

1. **Sub-pixel error on synthetic shifts** (no ground truth needed): the right image is the left one
   shifted by a known disparity d (``right(u) = left(u + d)``, bicubic), for d over two pixels in
   1/8 px steps (two: SGBM on the half-size pair of the preset locks to every second pixel); the error is the matcher's disparity minus d at every pixel or keypoint with a
   depth. A matcher that "pixel-locks" (sub-pixel estimates pulled to whole pixels, a known trait of
   semi-global matching) shows an error that runs from about -frac(d) to 1 - frac(d); its mean over
   d is the matcher's bias.
2. **Two-frame scale against the GT**: for frame pairs (k, k + gap), PnP (EPnP in RANSAC, then
   Levenberg-Marquardt on the inliers) of frame k's keypoints, lifted with the matcher's depth,
   against their ORB matches in frame k + gap; the length of the translation over the GT's. Also
   for the keypoints nearer and farther than ``split_m``: a constant disparity offset (for instance
   a small yaw between the rectified cameras) makes far depths wrong by more than near ones, a
   wrong baseline makes all of them wrong by the same factor.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from rich.table import Table

from app.config import load_config
from app.console import rich_console
from slam.datasets import build_dataset
from slam.depth import StereoDepth
from slam.features import FeatureConfig, OrbExtractor, backproject, depth_at_keypoints, extract_features
from slam.geometry import inv_se3
from slam.stereo_sparse import SparseStereo, SparseStereoConfig
from slam.types import Camera, Frame

MATCHERS = ("sgbm", "sparse")


def _gray_frame(left: np.ndarray, right: np.ndarray) -> Frame:
    """A stereo ``Frame`` of a gray (H, W) uint8 pair, for ``StereoDepth.depth``."""
    return Frame(0, 0.0, cv2.cvtColor(left, cv2.COLOR_GRAY2RGB), rgb_right=cv2.cvtColor(right, cv2.COLOR_GRAY2RGB))


def _keypoint_depth(matcher: str, sgbm: StereoDepth, sparse: SparseStereo, left, right, feats) -> np.ndarray:
    """(N,) float32 metres at the keypoints of ``feats`` (0 = none) from one matcher."""
    if matcher == "sgbm":
        return depth_at_keypoints(sgbm.depth(_gray_frame(left, right)), feats.uv_raw)
    return sparse.keypoint_depth(left, right, feats)


def subpixel_errors(left: np.ndarray, camera: Camera, sgbm: StereoDepth, sparse: SparseStereo, features: FeatureConfig,
                    base_px: float = 20.0, span_px: float = 2.0, steps: int = 16, border_px: int = 160) -> dict[str, np.ndarray]:
    """Mean disparity error (px) per synthetic shift ``base_px + span_px * i / steps``, i = 0..steps-1, per matcher.

    left: (H, W) uint8. The ``border_px`` leftmost columns (no match in the right image) are left
    out. Returns {matcher: (steps,) float64}; errors beyond 2 px (mismatches) are not averaged.
    """
    h, w = left.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    feats = extract_features(OrbExtractor(features), left, None, camera)
    keep = feats.uv_raw[:, 0] >= border_px
    bf = camera.fx * camera.baseline_m
    out = {m: np.zeros(steps) for m in MATCHERS}
    for i in range(steps):
        d0 = base_px + span_px * i / steps
        right = cv2.remap(left, xs + np.float32(d0), ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        dense = sgbm.depth(_gray_frame(left, right))
        dense[:, :border_px] = 0
        with np.errstate(divide="ignore"):
            errs = {"sgbm": bf / dense[dense > 0] - d0}
        z = sparse.keypoint_depth(left, right, feats)
        errs["sparse"] = bf / z[(z > 0) & keep] - d0
        for m, e in errs.items():
            e = e[np.abs(e) < 2.0]
            out[m][i] = float(np.mean(e)) if len(e) else np.nan
    return out


def _median(v: np.ndarray) -> float:
    """Median of the finite values; NaN when there are none."""
    v = v[np.isfinite(v)]
    return float(np.median(v)) if len(v) else float("nan")


def _pnp_translation(X: np.ndarray, uv: np.ndarray, K: np.ndarray) -> float | None:
    """|t| of the PnP pose of points X (N, 3) seen at uv (N, 2); None when RANSAC keeps under 15."""
    if len(X) < 25:
        return None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, K, None, reprojectionError=2.0, iterationsCount=300, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 15:
        return None
    inl = inl.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], K, None, rvec, tvec)
    return float(np.linalg.norm(tvec))


def pair_scales(ds, sgbm: StereoDepth, sparse: SparseStereo, features: FeatureConfig, gap: int, split_m: float,
                n_pairs: int | None = None) -> dict:
    """|t_PnP| / |t_GT| per frame pair (k, k + gap), k < ``n_pairs`` (default: all), per matcher and depth band ("all", "near", "far").

    Returns {matcher: {band: (pairs,) float64, NaN where PnP failed}}.
    """
    K, extractor = ds.camera.K, OrbExtractor(features)
    bfm = cv2.BFMatcher(cv2.NORM_HAMMING)
    out = {m: {b: [] for b in ("all", "near", "far")} for m in MATCHERS}
    cache: dict[int, tuple] = {}

    def frame(k: int) -> tuple:
        """(left gray, right gray, left features) of frame k, read and extracted once for both its pairs."""
        if k not in cache:
            f = ds[k]
            left = cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY)
            cache[k] = (left, cv2.cvtColor(f.rgb_right, cv2.COLOR_RGB2GRAY), extract_features(extractor, left, None, ds.camera))
        return cache[k]

    for k in range(min(len(ds) - gap, n_pairs or len(ds))):
        left, right, a = frame(k)
        b = frame(k + gap)[2]
        del cache[k]  # later pairs start after k
        knn = bfm.knnMatch(a.desc, b.desc, k=2)
        pairs = np.array([(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance],
                         np.int64).reshape(-1, 2)
        t_gt = float(np.linalg.norm((inv_se3(ds.gt_poses[k]) @ ds.gt_poses[k + gap])[:3, 3]))
        for m in MATCHERS:
            z = _keypoint_depth(m, sgbm, sparse, left, right, a)
            i, j = pairs[z[pairs[:, 0]] > 0].T
            X = backproject(a.uv[i], z[i], K)
            for band, sel in (("all", np.ones(len(i), bool)), ("near", z[i] < split_m), ("far", z[i] >= split_m)):
                t = _pnp_translation(X[sel], b.uv[j][sel], K)
                out[m][band].append(np.nan if t is None or t_gt < 0.05 else t / t_gt)
    return {m: {band: np.array(v) for band, v in bands.items()} for m, bands in out.items()}


def bench_stereo(path: Path, sequence: str, gaps: tuple[int, ...] = (1, 3), split_m: float = 15.0) -> dict:
    """Print and return both measurements (module docstring) on a KITTI stereo sequence with GT poses."""
    ds = build_dataset("kitti", path, sequence)
    if not ds.has_stereo or ds.gt_poses is None:
        raise SystemExit(f"{path}: needs stereo pairs and GT poses")
    preset = load_config(Path(__file__).resolve().parents[1] / "configs" / "kitti_stereo.yaml").slam
    sgbm = StereoDepth(preset.depth, ds.camera)
    sparse = SparseStereo(ds.camera, preset.frontend.features, SparseStereoConfig(), preset.depth.min_depth_m, preset.depth.max_depth_m)
    features = preset.frontend.features.model_copy(update={"n_features": 2000})  # more points: steadier PnP scales
    console = rich_console()

    errs = subpixel_errors(cv2.cvtColor(ds[0].rgb, cv2.COLOR_RGB2GRAY), ds.camera, sgbm, sparse, features)
    console.print(f"disparity error (px) on synthetic shifts of {ds.description} frame 0: right = left shifted by d = 20, 20.125 .. 21.875 px")
    for m, e in errs.items():
        console.print(f"  {m:6s} mean (bias) {np.nanmean(e):+.3f}  max |err| {np.nanmax(np.abs(e)):.3f}  per d: {' '.join(f'{x:+.2f}' for x in e)}")

    out = {"subpixel_error_px": {m: e.tolist() for m, e in errs.items()}, "pairs": {}}
    tab = Table(title=f"two-frame PnP translation / GT's, {ds.description} (median over pairs; near / far: depth below / above {split_m:g} m)")
    for c in ("gap", "matcher", "all", "frames 0-24", "later", "near", "far", "pairs"):
        tab.add_column(c)
    for gap in gaps:
        res = pair_scales(ds, sgbm, sparse, features, gap, split_m)
        out["pairs"][gap] = {m: {b: _median(v) for b, v in bands.items()} for m, bands in res.items()}
        for m, bands in res.items():
            a = bands["all"]
            tab.add_row(str(gap), m, *(f"{_median(v):.4f}" for v in (a, a[:25], a[25:], bands["near"], bands["far"])),
                        str(int(np.isfinite(a).sum())))
    console.print(tab)
    return out
