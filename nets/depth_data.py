"""Training samples for the depth networks: sources and the seed's augmentations.

Sources (``DepthSourceConfig.kind``), each built from any registered dataset loader:

- ``rgbd``: frames with dense depth (synthetic scene, TUM RGB-D, NYU Depth V2 labeled ``.mat`` or
  raw folders, any RGB-D folder): supervision is the dataset's depth.
- ``stereo``: rectified stereo pairs (KITTI): OpenCV SGBM depth of the left image as pseudo ground truth.
- ``posed``: a posed monocular sequence (ground-truth or otherwise known poses): sparse metric
  depth triangulated from ORB matches (``nets.sparse_depth``), and the neighbouring frames with
  their relative poses for the optional photometric loss.

Augmentation (seed 004: scale, rotation, crop, colour, brightness), applied so that depth stays
consistent: rotating by 90/180 degrees rotates the depth map; zooming the image by s divides depth
by s (a zoomed view looks like a closer scene, Eigen et al. 2014); crops and horizontal flips
leave depth values unchanged; colour and brightness touch the image only. Sparse depth travels as
(u, v, z) points and is rasterised (nearest point wins) after the geometric transform, so no point
is lost to interpolation.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from nets.sparse_depth import SparseDepthConfig, sparse_depth_sequence
from slam.errors import DatasetError

log = logging.getLogger(__name__)


class DepthSourceConfig(BaseModel):
    """One source of training or evaluation images with depth."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["rgbd", "stereo", "posed"] = "rgbd"
    """rgbd: the dataset's dense depth; stereo: SGBM on rectified pairs; posed: sparse triangulated depth."""
    loader: str = "synthetic"
    """Dataset loader (``semslam datasets``): synthetic, tum, nyu, kitti, ..."""
    path: str | None = None
    """Dataset path (not needed by synthetic)."""
    sequence: str | None = None
    """Sequence inside the dataset (KITTI 07)."""
    options: dict[str, Any] = Field(default_factory=dict)
    """Loader options (synthetic: n_frames, width, height, seed, trajectory)."""
    start: int = Field(0, ge=0)
    """First frame used."""
    stop: int | None = None
    """One past the last frame used (all when unset). Triangulation neighbours stay inside [start, stop)."""
    step: int = Field(1, ge=1)
    """Use every step-th frame of [start, stop) as a sample (neighbours may be any frame inside)."""
    min_depth_m: float = Field(0.1, gt=0)
    """Ground-truth depth below this is invalid."""
    max_depth_m: float = Field(60.0, gt=0)
    """Ground-truth depth above this is invalid."""
    sparse: SparseDepthConfig = SparseDepthConfig()
    """posed: how sparse depth is triangulated."""
    poses_from: str | None = None
    """posed: a semslam results folder whose tracked (loop-corrected) poses replace the dataset's
    ground truth (``semslam train depth --from-run``: depth learnt from the user's own video). Its
    frames must cover [start, stop); the depths then have the run's scale."""
    scale_to_network: str | None = None
    """posed: a depth network (checkpoint path) that sets the scale of the sparse depths (and of the
    neighbours' translations), by the median ratio of its depth to them (``scale_per``), so the
    structure comes from the poses and the scale from the network. ``--from-run`` sets it to the
    network the run used: a monocular run's map has an arbitrary scale, which this makes metric."""
    scale_per: Literal["frame", "sequence"] = "sequence"
    """scale_to_network: one factor for the whole sequence (the median of the frames' ratios), or one per
    frame. Per frame bakes the network's own frame-to-frame scale errors into the targets: on KITTI 07
    (``--from-run`` on the shipped network's run from frame 0) the fine-tuned network then tracked at ATE
    Sim(3) median 0.350 m over five starts against 0.181 m per sequence (BA depth sigma 1.2 z); its depth
    on frames 100-159 had rel 0.121 against 0.093 (benchmarks/NOTES.md)."""
    photometric_neighbours: tuple[int, ...] = (-1, 1)
    """posed: frame offsets of the source images for the photometric loss (used when its weight > 0)."""


class AugmentConfig(BaseModel):
    """The seed's augmentations (all switchable; ``enabled: false`` gives plain resizing)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    """Off: every sample is the image resized to the network input, unchanged."""
    scales: tuple[float, ...] = (1.0, 1.25, 1.5)
    """Zoom factors relative to the plain resize (the seed's 200x150 / 400x300 / 800x600 ladder,
    from which the network input is cropped); depth is divided by the zoom."""
    rotations_deg: tuple[int, ...] = (0, 90, -90, 180)
    """Rotations to draw from (multiples of 90; the seed uses 180 and +-90). Posed samples used for
    the photometric loss are never rotated."""
    rotation_prob: float = Field(0.25, ge=0, le=1)
    """Probability of a rotation other than 0."""
    hflip_prob: float = Field(0.5, ge=0, le=1)
    """Probability of a horizontal flip (not in the seed; standard and depth-neutral)."""
    color_range: tuple[float, float] = (0.8, 1.2)
    """Per-channel colour multiplication range (the seed's colour augmentation)."""
    brightness_range: tuple[float, float] = (-0.1, 0.1)
    """Additive brightness offset range, in units of full scale (the seed's brightness)."""


@dataclass
class DepthSample:
    """One image and its depth supervision, before augmentation.

    rgb: (H, W, 3) uint8. depth_m: (H, W) float32 metres (0 = invalid) or None. points: (N, 3)
    float32 [u, v, depth_m] sparse depth or None. K: (3, 3) float64. neighbours: list of (rgb
    (H, W, 3) uint8, T_src_tgt (4, 4) float64) for the photometric loss.
    """

    rgb: np.ndarray
    K: np.ndarray
    depth_m: np.ndarray | None = None
    points: np.ndarray | None = None
    neighbours: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    name: str = ""


TRACKED_STATES = ("INIT", "OK", "RELOCALIZED")
"""``timings.csv`` states of a frame with a tracked pose."""


def tracked_frames(run_dir: str | Path) -> dict[int, int]:
    """Frame index -> its row in the run's ``poses_kitti.txt`` (row k of both files is the same
    frame), for the frames a semslam run in ``run_dir`` tracked (``timings.csv`` state)."""
    timings = Path(run_dir) / "timings.csv"
    if not timings.is_file():
        raise DatasetError(f"{timings}: not found; expected a semslam results folder")
    rows = [line.split(",", 2) for line in timings.read_text().splitlines()[1:] if line.strip()]
    return {int(r[0]): k for k, r in enumerate(rows) if len(r) > 1 and r[1] in TRACKED_STATES}


def run_poses(run_dir: str | Path, frames: range) -> np.ndarray:
    """T_world_cam (len(frames), 4, 4) of ``frames`` as the semslam run in ``run_dir`` tracked them
    (``tracked_frames``). Frames the run has no pose for (before its initialisation, or lost) are an
    error naming them."""
    from slam.metrics import read_kitti

    run_dir = Path(run_dir)
    poses_file = run_dir / "poses_kitti.txt"
    if not poses_file.is_file():
        raise DatasetError(f"{poses_file}: not found; expected a semslam results folder")
    rows = tracked_frames(run_dir)
    P = read_kitti(poses_file)
    missing = [i for i in frames if rows.get(i, len(P)) >= len(P)]
    if missing:
        raise DatasetError(f"{run_dir}: the run has no tracked pose for {len(missing)} of frames "
                           f"{frames.start}-{frames.stop - 1} (first: {missing[0]}); pick start/stop inside what it tracked")
    return P[[rows[i] for i in frames]]


def load_source(cfg: DepthSourceConfig, with_neighbours: bool = False, cache_dir: str | Path | None = None) -> list[DepthSample]:
    """All samples of one source (in memory). ``cache_dir``: keep triangulated sparse depth there
    (one ``.npz`` per source configuration), so repeated runs skip the triangulation."""
    import cv2

    from slam.datasets import build_dataset
    from slam.depth import DepthConfig, StereoDepth, validate_depth

    ds = build_dataset(cfg.loader, cfg.path, cfg.sequence, **cfg.options)
    stop = len(ds) if cfg.stop is None else min(cfg.stop, len(ds))
    frames = range(cfg.start, stop)
    if len(frames) == 0:
        raise DatasetError(f"{ds.description}: no frames in [{cfg.start}, {stop})")
    K = ds.camera.K.astype(np.float64)
    picked = list(frames)[:: cfg.step]
    tag = f"{cfg.loader}:{cfg.sequence or ''}"
    samples: list[DepthSample] = []
    if cfg.kind == "rgbd":
        for i in picked:
            f = ds[i]
            if f.depth_m is None:
                raise DatasetError(f"{ds.description}: frame {i} has no depth; use kind 'stereo' or 'posed' for this dataset")
            samples.append(DepthSample(f.rgb, K, depth_m=validate_depth(f.depth_m, cfg.min_depth_m, cfg.max_depth_m), name=f"{tag}/{i}"))
    elif cfg.kind == "stereo":
        stereo = StereoDepth(DepthConfig(source="stereo", min_depth_m=cfg.min_depth_m, max_depth_m=cfg.max_depth_m), ds.camera)
        for i in picked:
            f = ds[i]
            samples.append(DepthSample(f.rgb, K, depth_m=stereo.depth(f), name=f"{tag}/{i}"))
    else:
        if cfg.poses_from is not None:
            poses = run_poses(cfg.poses_from, frames)
        elif ds.gt_poses is None:
            raise DatasetError(f"{ds.description}: kind 'posed' needs poses (this dataset has no ground truth; "
                               f"poses_from can take them from a semslam run)")
        else:
            poses = ds.gt_poses[cfg.start:stop]
        rgbs = [ds[i].rgb for i in frames]
        cache = None
        if cache_dir is not None:
            # The cached depths are the triangulated ones, before any scale_to_network.
            key = hashlib.sha1((cfg.model_dump_json(exclude={"scale_to_network"}) + ds.description).encode()).hexdigest()[:12]
            cache = Path(cache_dir) / f"sparse_depth_{key}.npz"
        if cache is not None and cache.is_file():
            with np.load(cache) as z:
                points = [z[f"f{k}"] for k in range(len(frames))]
        else:
            grays = [cv2.cvtColor(r, cv2.COLOR_RGB2GRAY) for r in rgbs]
            points = sparse_depth_sequence(grays, poses, K, cfg.sparse)
            if cache is not None:
                cache.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(cache, **{f"f{k}": p for k, p in enumerate(points)})
        T_cam_world = np.linalg.inv(poses)
        teacher = None
        if cfg.scale_to_network:
            from nets.depth import load_depth_predictor

            teacher = load_depth_predictor(cfg.scale_to_network)
        ks = list(range(0, len(frames), cfg.step))
        frame_scale = {k: _median_scale(teacher.predict(rgbs[k]), points[k]) for k in ks
                       if teacher is not None and len(points[k])}
        scales = list(frame_scale.values())  # the frames' own ratios, for the log
        if cfg.scale_per == "sequence" and scales:
            frame_scale = dict.fromkeys(frame_scale, float(np.median(scales)))
        for k in ks:
            pts = points[k].copy()
            s = frame_scale.get(k, 1.0)
            pts[:, 2] *= s
            nb = []
            if with_neighbours:
                for o in cfg.photometric_neighbours:
                    if 0 <= k + o < len(frames):
                        T = T_cam_world[k + o] @ poses[k]
                        T[:3, 3] *= s  # the neighbour's motion in the frame's new scale
                        nb.append((rgbs[k + o], T))
            pts = pts[(pts[:, 2] >= cfg.min_depth_m) & (pts[:, 2] <= cfg.max_depth_m)]
            samples.append(DepthSample(rgbs[k], K, points=pts, neighbours=nb, name=f"{tag}/{cfg.start + k}"))
        log.info("%s: %d frames, %.0f sparse depths per frame", tag, len(samples), np.mean([len(s.points) for s in samples]))
        if scales:
            log.info("%s: sparse depths scaled to %s per %s: median factor %.3f (frames %.3f-%.3f)", tag,
                     cfg.scale_to_network, cfg.scale_per, np.median(scales), min(scales), max(scales))
    return samples


def _median_scale(depth_m: np.ndarray, pts: np.ndarray) -> float:
    """Median of depth_m (H, W) at the sparse points pts (N, 3: u, v, depth) over their depth; 1 if none is valid."""
    from slam.features import depth_at_keypoints

    d = depth_at_keypoints(depth_m, pts[:, :2])
    ok = (d > 0) & (pts[:, 2] > 0) & np.isfinite(d)
    return float(np.median(d[ok] / pts[ok, 2])) if ok.any() else 1.0


# ----------------------------------------------------------------------------------------------
# Augmentation


def _rot90(img: np.ndarray, k: int) -> np.ndarray:
    return np.ascontiguousarray(np.rot90(img, k)) if k % 4 else img


def _rot90_points(pts: np.ndarray, k: int, h: int, w: int) -> np.ndarray:
    """Pixel coords of ``np.rot90(img, k)`` (counter-clockwise k times) for points (N, 2+) of an (h, w) image."""
    out = pts.copy()
    for _ in range(k % 4):
        u, v = out[:, 0].copy(), out[:, 1].copy()
        out[:, 0], out[:, 1] = v, (w - 1) - u
        h, w = w, h
    return out


def rasterize_points(points: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Sparse depth (N, 3) [u, v, z] -> (h, w) float32 map, nearest pixel, closest point wins, 0 elsewhere."""
    h, w = hw
    out = np.full(h * w, np.inf, dtype=np.float32)
    if len(points):
        u = np.round(points[:, 0]).astype(np.int64)
        v = np.round(points[:, 1]).astype(np.int64)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (points[:, 2] > 0)
        np.minimum.at(out, v[ok] * w + u[ok], points[ok, 2].astype(np.float32))
    out[~np.isfinite(out)] = 0
    return out.reshape(h, w)


@dataclass
class TrainItem:
    """One augmented sample at the network input size (h, w).

    image: (h, w, 3) float32 in [0, 1] after colour/brightness. plain: (h, w, 3) float32 in [0, 1]
    without them (photometric target). depth_m: (h, w) float32 metres, 0 = no supervision.
    K: (3, 3) float64 of the (h, w) image. sources: list of ((h, w, 3) float32 [0, 1], T_src_tgt (4, 4)).
    """

    image: np.ndarray
    plain: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    sources: list[tuple[np.ndarray, np.ndarray]]


def make_item(s: DepthSample, input_hw: tuple[int, int], aug: AugmentConfig, rng: np.random.Generator,
              with_sources: bool = False, flip: bool | None = None) -> TrainItem:
    """Resize, augment and crop one sample to the network input (module docstring).

    ``flip`` forces the horizontal flip on or off (even with augmentation disabled); None draws it.
    """
    import cv2

    h, w = input_hw
    H0, W0 = s.rgb.shape[:2]
    base = max(h / H0, w / W0)  # plain resize: cover the input, crop the rest (the canonical camera)
    on = aug.enabled
    rot = 0
    if on and not (with_sources and s.neighbours) and rng.random() < aug.rotation_prob:
        choices = [r for r in aug.rotations_deg if r % 360]
        rot = int(rng.choice(choices)) if choices else 0
    k = (rot // 90) % 4
    zoom = float(rng.choice(aug.scales)) if on else 1.0
    Hr, Wr = (W0, H0) if k % 2 else (H0, W0)
    scale = max(h / Hr, w / Wr) * zoom
    depth_factor = 1.0 / (scale / base)  # zooming in brings the scene closer
    Hs, Ws = max(h, int(round(Hr * scale))), max(w, int(round(Wr * scale)))
    y0 = int(rng.integers(0, Hs - h + 1)) if on else (Hs - h) // 2
    x0 = int(rng.integers(0, Ws - w + 1)) if on else (Ws - w) // 2
    if flip is None:
        flip = on and rng.random() < aug.hflip_prob
    sx, sy = Ws / Wr, Hs / Hr

    def geo(img: np.ndarray, interp: int) -> np.ndarray:
        img = cv2.resize(_rot90(img, k), (Ws, Hs), interpolation=interp)[y0:y0 + h, x0:x0 + w]
        return np.ascontiguousarray(img[:, ::-1]) if flip else img

    plain = geo(s.rgb, cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR).astype(np.float32) / 255.0
    if s.points is not None:
        pts = _rot90_points(s.points, k, H0, W0)
        pts[:, 0] = (pts[:, 0] + 0.5) * sx - 0.5 - x0
        pts[:, 1] = (pts[:, 1] + 0.5) * sy - 0.5 - y0
        if flip:
            pts[:, 0] = (w - 1) - pts[:, 0]
        pts[:, 2] *= depth_factor
        depth = rasterize_points(pts, (h, w))
    elif s.depth_m is not None:
        depth = geo(s.depth_m, cv2.INTER_NEAREST) * np.float32(depth_factor)
    else:
        depth = np.zeros((h, w), np.float32)
    image = plain
    if on:
        image = plain * rng.uniform(*aug.color_range, size=3).astype(np.float32) + np.float32(rng.uniform(*aug.brightness_range))
        image = np.clip(image, 0.0, 1.0)
    K = s.K.copy()
    sources: list[tuple[np.ndarray, np.ndarray]] = []
    if with_sources and s.neighbours and k == 0:
        K[0] *= sx
        K[1] *= sy
        K[0, 2] += 0.5 * sx - 0.5 - x0
        K[1, 2] += 0.5 * sy - 0.5 - y0
        F = np.diag([-1.0, 1.0, 1.0, 1.0])
        if flip:
            K[0, 2] = (w - 1) - K[0, 2]
        for rgb_n, T in s.neighbours:
            src = geo(rgb_n, cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR).astype(np.float32) / 255.0
            # Zooming scales depth by depth_factor, so translations scale with it; a flip mirrors x.
            T = T.copy()
            T[:3, 3] *= depth_factor
            sources.append((src, F @ T @ F if flip else T))
    return TrainItem(image.astype(np.float32), plain, depth.astype(np.float32), K, sources)
