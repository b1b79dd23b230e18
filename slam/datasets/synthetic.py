"""A synthetic stand-in scene that semslam renders itself: a textured room with a few labelled objects.

This is oracle data, not a sensor: depth is exact (ray cast, metres), poses are exact, and every
object has a ground-truth COCO class name, instance id, oriented 3D box and per-pixel mask. It is
the built-in scene of ``semslam demo`` and the workhorse fixture of the SLAM tests; nothing is read
from disk except the sample photographs that ship inside scikit-image (no downloads).

World frame: x east, y north, z up, metres. The room is the box [-3, 3] x [-2.5, 2.5] x [0, 3]
(floor z = 0, ceiling z = 3). Camera frame: OpenCV (x right, y down, z forward). Poses are
``T_world_cam`` (4, 4) float64.

Surfaces wear collages of scikit-image photographs (random crops, scales, tints) over multi-scale
noise, plus random shapes, so every view has dense, high-contrast, non-repetitive ORB texture.
Objects are oriented boxes (crates on the floor and thin billboards) wearing photographs of COCO
things (astronaut -> person, chelsea -> cat, coffee -> cup, motorcycle -> motorcycle, page -> book);
those photographs never appear in the wall collages, so the labels are the whole truth.
Frames are rendered lazily and deterministically by vectorised ray casting in numpy (bilinear
texture lookup through ``cv2.remap``, per-face shading baked into the textures).
"""

from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam.datasets.base import Dataset, register_dataset
from slam.errors import DatasetError
from slam.types import Camera, Frame

log = logging.getLogger(__name__)

TRAJECTORIES = ("loop", "rotation", "line")
ROOM_MIN_M = np.array([-3.0, -2.5, 0.0])
ROOM_MAX_M = np.array([3.0, 2.5, 3.0])

# Photographs used for wall/floor/ceiling collages: none of them shows a COCO thing.
_COLLAGE_PHOTOS = (
    "brick", "grass", "gravel", "rocket", "hubble_deep_field", "immunohistochemistry", "retina",
    "colorwheel", "coins", "moon", "text", "cell", "logo",
)

_LIGHT_DIR = np.array([0.35, -0.5, 0.8]) / np.linalg.norm([0.35, -0.5, 0.8])
_PAD = 2  # texels of replicated border around every texture in the atlas (bilinear lookups)


@dataclass(frozen=True)
class _ObjectSpec:
    class_name: str
    photo: str
    kind: str  # "billboard": photo on the +y face only; "crate": photo on the sides and top
    center_world: tuple[float, float, float]
    size_m: tuple[float, float, float]  # extents along the object's x, y, z axes
    yaw_offset_deg: float  # yaw relative to facing the room centre with the +y face


_OBJECTS = (
    _ObjectSpec("person", "astronaut", "billboard", (2.2, -0.7, 0.85), (0.9, 0.04, 1.7), 10.0),
    _ObjectSpec("motorcycle", "motorcycle", "billboard", (-0.9, 1.9, 0.9), (1.5, 0.04, 1.0), -15.0),
    _ObjectSpec("cat", "chelsea", "crate", (-2.1, -1.0, 0.35), (0.9, 0.6, 0.7), 20.0),
    _ObjectSpec("cup", "coffee", "crate", (0.6, -1.9, 0.3), (0.75, 0.5, 0.6), -25.0),
    _ObjectSpec("book", "page", "crate", (1.5, 1.6, 0.25), (0.8, 0.4, 0.5), 30.0),
)


@register_dataset("synthetic")
class SyntheticScene(Dataset):
    """The synthetic room, seen along one of the built-in camera trajectories.

    Options (all keyword): ``n_frames`` (>= 2), ``width``/``height`` (pixels; the 640x480
    intrinsics fx = fy = 525, cx = 319.5, cy = 239.5 are scaled to them), ``seed`` (textures and
    noise; same seed gives bit-identical frames), ``trajectory`` ("loop": an outward-looking
    ~5 m closed loop whose last pose equals the first; "rotation": a yaw sweep of +-60 degrees in
    place; "line": a 2.5 m sideways straight line), ``depth_noise_m`` (depth noise std is
    ``depth_noise_m * z**2``, z in metres) and ``image_noise`` (std of additive gray noise, in 8-bit
    levels), ``blackout_start`` / ``blackout_frames`` (that many frames from that index show a black
    image with no depth: a covered camera, for tracking loss and the atlas). ``path`` is ignored. ``sequence`` is a label that defaults to the trajectory name; a
    sequence equal to a trajectory name selects that trajectory.

    Attributes besides the ``Dataset`` ones: ``objects`` list of dicts with ``instance_id`` int,
    ``class_name`` str (COCO), ``center_world`` (3,) float64 metres, ``size_m`` (3,) float64 box
    extents along the object axes, ``R_world_obj`` (3, 3) float64; ``trajectory`` str; ``seed``;
    ``fps``; ``room_min_m``/``room_max_m`` (3,) world corners of the room.

    Each frame carries exact ``depth_m`` and ``annotations``: ``boxes_xyxy`` (K, 4) float32 pixel
    edges [x0, y0, x1, y1) of the objects with at least ``min_box_pixels`` visible pixels,
    ``labels`` list of K class names, ``instance_ids`` (K,) int32 and ``instance_mask`` (H, W)
    int32 (0 = room, else the instance id). Frames are rendered on demand (about 20 ms at 640x480);
    the texture atlas (about 40 MB) is built on the first render, in about 1 s.
    """

    has_depth = True
    has_stereo = False
    fps = 30.0
    texel_size_m = 0.004
    min_box_pixels = 20

    def __init__(
        self,
        path: str | Path | None = None,
        sequence: str | None = None,
        *,
        n_frames: int = 300,
        width: int = 640,
        height: int = 480,
        seed: int = 0,
        trajectory: str = "loop",
        depth_noise_m: float = 0.0,
        image_noise: float = 0.0,
        blackout_start: int = 0,
        blackout_frames: int = 0,
    ) -> None:
        n_frames = _int_option("n_frames", n_frames, 2, 1_000_000)
        width = _int_option("width", width, 16, 4096)
        height = _int_option("height", height, 16, 4096)
        seed = _int_option("seed", seed, 0, 2**63 - 1)
        depth_noise_m = _float_option("depth_noise_m", depth_noise_m)
        image_noise = _float_option("image_noise", image_noise)
        blackout_start = _int_option("blackout_start", blackout_start, 0, 1_000_000)
        blackout_frames = _int_option("blackout_frames", blackout_frames, 0, 1_000_000)
        self.blackout = range(blackout_start, blackout_start + blackout_frames)
        if trajectory not in TRAJECTORIES:
            raise DatasetError(f"synthetic: unknown trajectory {trajectory!r}; expected one of {', '.join(TRAJECTORIES)}")
        if sequence in TRAJECTORIES and sequence != trajectory:
            if trajectory != "loop":
                raise DatasetError(f"synthetic: sequence {sequence!r} contradicts trajectory {trajectory!r}; give one of them")
            trajectory = sequence

        self.trajectory = trajectory
        self.sequence = str(sequence) if sequence else trajectory
        self.seed = seed
        self.depth_noise_m = depth_noise_m
        self.image_noise = image_noise
        self.room_min_m = ROOM_MIN_M.copy()
        self.room_max_m = ROOM_MAX_M.copy()

        sx, sy = width / 640.0, height / 480.0
        K = np.array([[525.0 * sx, 0.0, 320.0 * sx - 0.5], [0.0, 525.0 * sy, 240.0 * sy - 0.5], [0.0, 0.0, 1.0]])
        self.camera = Camera(K=K, width=width, height=height, dist=np.zeros(5))
        self.gt_poses = _trajectory_poses(trajectory, n_frames)
        self.timestamps_s = np.arange(n_frames, dtype=np.float64) / self.fps

        self.objects = []
        for k, spec in enumerate(_OBJECTS, start=1):
            c = np.array(spec.center_world, dtype=np.float64)
            yaw = math.atan2(-c[1], -c[0]) - math.pi / 2 + math.radians(spec.yaw_offset_deg)
            self.objects.append(
                {
                    "instance_id": k,
                    "class_name": spec.class_name,
                    "center_world": c,
                    "size_m": np.array(spec.size_m, dtype=np.float64),
                    "R_world_obj": _rot_z(yaw),
                }
            )

        # Unnormalised camera rays (x, y, 1): the ray parameter of a hit is its depth z.
        u = (np.arange(width, dtype=np.float64) - K[0, 2]) / K[0, 0]
        v = (np.arange(height, dtype=np.float64) - K[1, 2]) / K[1, 1]
        self._ray_x = np.ascontiguousarray(np.broadcast_to(u[None, :], (height, width)), dtype=np.float32)
        self._ray_y = np.ascontiguousarray(np.broadcast_to(v[:, None], (height, width)), dtype=np.float32)

        self._atlas: np.ndarray | None = None  # built on the first render (about 1 s)

    def __len__(self) -> int:
        return len(self.gt_poses)

    def _load(self, i: int) -> Frame:
        T = self.gt_poses[i].copy()
        rgb, depth_m, mask = self.render(T)
        if self.depth_noise_m > 0 or self.image_noise > 0:
            rng = np.random.default_rng((self.seed, i))
            if self.depth_noise_m > 0:
                noise = rng.standard_normal(depth_m.shape, dtype=np.float32)
                depth_m = np.maximum(depth_m + np.float32(self.depth_noise_m) * depth_m * depth_m * noise, np.float32(0.01))
            if self.image_noise > 0:
                gray = rng.standard_normal(depth_m.shape, dtype=np.float32) * np.float32(self.image_noise)
                rgb = np.clip(rgb.astype(np.float32) + gray[:, :, None], 0, 255).round().astype(np.uint8)
        if i in self.blackout:
            rgb, depth_m, mask = np.zeros_like(rgb), np.zeros_like(depth_m), np.zeros_like(mask)
        return Frame(
            index=i,
            timestamp_s=float(self.timestamps_s[i]),
            rgb=rgb,
            depth_m=depth_m,
            T_world_cam=T,
            annotations=self._annotations(mask),
        )

    def render(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render the scene, without noise, from any camera pose inside the room.

        T_world_cam: (4, 4) float64 pose, camera frame OpenCV. Returns ``rgb`` (H, W, 3) uint8,
        ``depth_m`` (H, W) float32 metres (z in the camera frame, > 0 everywhere) and
        ``instance_mask`` (H, W) int32 (0 = room surface, else the object's instance id).
        """
        import cv2

        if self._atlas is None:
            t0 = time.perf_counter()
            self._build_textures(np.random.default_rng(self.seed))
            log.debug("synthetic scene (seed %d) textured in %.2f s, atlas %s", self.seed, time.perf_counter() - t0, self._atlas.shape)
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_cam must be a finite (4, 4) matrix, got shape {T.shape}")
        o = T[:3, 3]
        if np.any(o <= self.room_min_m) or np.any(o >= self.room_max_m):
            raise ValueError(f"camera position {o.round(3).tolist()} is outside the room")
        R = T[:3, :3]
        X, Y = self._ray_x, self._ray_y
        f32 = np.float32

        # World ray directions; the room is a box seen from inside, so each ray exits through
        # the face of the axis whose slab it leaves first.
        d = [f32(R[a, 0]) * X + f32(R[a, 1]) * Y + f32(R[a, 2]) for a in range(3)]
        t_axis, pos_side = [], []
        with np.errstate(divide="ignore", invalid="ignore"):
            for a in range(3):
                pos = d[a] >= 0
                num = np.where(pos, f32(self.room_max_m[a] - o[a]), f32(o[a] - self.room_min_m[a]))
                t_axis.append(num / np.abs(d[a]))
                pos_side.append(pos)
            tx, ty, tz = t_axis
            use_x = (tx <= ty) & (tx <= tz)
            use_y = ~use_x & (ty <= tz)
            t = np.minimum(np.minimum(tx, ty), tz)
            face = np.where(use_x, pos_side[0], np.where(use_y, 2 + pos_side[1], 4 + pos_side[2])).astype(np.int32)

            # Objects: slab test in each object's frame, only over the pixels its box projects to.
            for k, ob in enumerate(self.objects):
                roi = self._object_roi(ob, R, o)
                if roi is None:
                    continue
                v0, v1, u0, u1 = roi
                Xs, Ys = X[v0:v1, u0:u1], Y[v0:v1, u0:u1]
                Ro = ob["R_world_obj"]
                M = Ro.T @ R
                ol = Ro.T @ (o - ob["center_world"])
                h = ob["size_m"] / 2
                t_in = t_out = ent_face = None
                for a in range(3):
                    da = f32(M[a, 0]) * Xs + f32(M[a, 1]) * Ys + f32(M[a, 2])
                    inv = f32(1.0) / da
                    t1 = f32(-h[a] - ol[a]) * inv
                    t2 = f32(h[a] - ol[a]) * inv
                    tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
                    fa = 2 * a + (da < 0).astype(np.int32)  # entering through -h when moving +
                    if t_in is None:
                        t_in, t_out, ent_face = tn, tf, fa
                    else:
                        later = tn > t_in
                        t_in = np.where(later, tn, t_in)
                        ent_face = np.where(later, fa, ent_face)
                        t_out = np.minimum(t_out, tf)
                t_roi, face_roi = t[v0:v1, u0:u1], face[v0:v1, u0:u1]
                hit = (t_in <= t_out) & (t_in > 0) & (t_in < t_roi)
                np.copyto(t_roi, t_in, where=hit)
                np.copyto(face_roi, ent_face + 6 * (k + 1), where=hit)

        # Texture lookup: per-face affine map from the world hit point to atlas pixels.
        p = [f32(o[a]) + t * d[a] for a in range(3)]
        c = np.take(self._face_coef, face, axis=0)
        map_x = c[..., 0] * p[0] + c[..., 1] * p[1] + c[..., 2] * p[2] + c[..., 3]
        map_y = c[..., 4] * p[0] + c[..., 5] * p[1] + c[..., 6] * p[2] + c[..., 7]
        rgb = cv2.remap(self._atlas, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = np.take(self._face_instance, face)
        return rgb, t, mask

    def _object_roi(self, ob: dict, R: np.ndarray, o: np.ndarray) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (v0, v1, u0, u1) covering the object's projected box, or None if unseen."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        corners_w = ob["center_world"] + (signs * ob["size_m"] / 2) @ ob["R_world_obj"].T
        pc = (corners_w - o) @ R
        H, W = self.camera.height, self.camera.width
        near = 1e-3
        front = pc[:, 2] > near
        if not front.any():
            return None
        if not front.all():
            # The box straddles the near plane: its visible part projects inside the hull of the
            # corners in front plus the points where the box edges cross the plane.
            edges = [(i, i ^ b) for i in range(8) for b in (1, 2, 4) if i < i ^ b]
            cut = [pc[i] + (near - pc[i, 2]) / (pc[j, 2] - pc[i, 2]) * (pc[j] - pc[i]) for i, j in edges if front[i] != front[j]]
            pc = np.vstack([pc[front], np.array(cut)])
            pc[:, 2] = np.maximum(pc[:, 2], near)
        K = self.camera.K
        u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
        v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
        u0, u1 = max(0, int(np.floor(u.min())) - 1), min(W, int(np.ceil(u.max())) + 2)
        v0, v1 = max(0, int(np.floor(v.min())) - 1), min(H, int(np.ceil(v.max())) + 2)
        if u0 >= u1 or v0 >= v1:
            return None
        return v0, v1, u0, u1

    def _annotations(self, mask: np.ndarray) -> dict:
        """2D boxes of the objects visible in ``mask`` ((H, W) int32 instance ids)."""
        counts = np.bincount(mask.ravel(), minlength=len(self.objects) + 1)
        boxes, labels, ids = [], [], []
        for ob in self.objects:
            k = ob["instance_id"]
            if counts[k] < self.min_box_pixels:
                continue
            m = mask == k
            rows = np.flatnonzero(m.any(axis=1))
            cols = np.flatnonzero(m.any(axis=0))
            boxes.append([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1])
            labels.append(ob["class_name"])
            ids.append(k)
        return {
            "boxes_xyxy": np.array(boxes, dtype=np.float32).reshape(-1, 4),
            "labels": labels,
            "instance_ids": np.array(ids, dtype=np.int32),
            "instance_mask": mask,
        }

    def _build_textures(self, rng: np.random.Generator) -> None:
        """Make every face texture, pack them into one atlas and tabulate the face lookups.

        Faces 0-5 are the room (2 * axis + side, side 1 = the max face); faces 6k..6k+5 are the
        faces of object k (same numbering in the object frame, side 1 = the + face).
        """
        import cv2

        sources = [img for img in (_photo(n, max_side=384) for n in _COLLAGE_PHOTOS) if img is not None]
        if not sources:
            log.warning("no scikit-image sample photographs found; the synthetic scene uses procedural textures only")
            sources = [_procedural_photo(rng) for _ in range(6)]
        ppm = 1.0 / self.texel_size_m

        faces = []  # (face geometry, texture uint8 (h, w, 3))
        room_c = (self.room_min_m + self.room_max_m) / 2
        room_size = self.room_max_m - self.room_min_m
        for geo in _box_faces(room_c, np.eye(3), room_size, inward=True):
            tex = _collage(rng, max(4, round(geo.height_m * ppm)), max(4, round(geo.width_m * ppm)), sources, self.texel_size_m)
            faces.append((geo, tex))
        for spec, ob in zip(_OBJECTS, self.objects):
            photo = _photo(spec.photo)
            if photo is None:
                log.warning("sample photograph %r unavailable; object %r gets a procedural texture", spec.photo, spec.class_name)
                photo = _procedural_photo(rng)
            for j, geo in enumerate(_box_faces(ob["center_world"], ob["R_world_obj"], ob["size_m"], inward=False)):
                wears_photo = j == 3 if spec.kind == "billboard" else j != 4
                if wears_photo:
                    tex = _crop_to_aspect(photo, geo.width_m / geo.height_m)
                else:
                    tex = _collage(rng, max(4, round(geo.height_m * ppm)), max(4, round(geo.width_m * ppm)), sources, self.texel_size_m)
                faces.append((geo, tex))

        # Shading baked per face: ambient plus one directional light.
        shaded = []
        for geo, tex in faces:
            gain = 0.62 + 0.38 * max(0.0, float(geo.normal @ _LIGHT_DIR))
            shaded.append(cv2.convertScaleAbs(tex, alpha=gain))
        offsets, atlas = _pack_atlas(shaded)

        coef = np.zeros((len(faces), 8), dtype=np.float64)
        for f, ((geo, tex), (ax, ay)) in enumerate(zip(faces, offsets)):
            su, sv = tex.shape[1] / geo.width_m, tex.shape[0] / geo.height_m
            coef[f, 0:3] = su * geo.u_dir
            coef[f, 3] = ax - 0.5 - su * (geo.u_dir @ geo.top_left)
            coef[f, 4:7] = sv * geo.v_dir
            coef[f, 7] = ay - 0.5 - sv * (geo.v_dir @ geo.top_left)
        self._face_coef = coef.astype(np.float32)
        self._face_instance = np.array([0] * 6 + [ob["instance_id"] for ob in self.objects for _ in range(6)], dtype=np.int32)
        self._atlas = atlas


@dataclass(frozen=True)
class _FaceGeometry:
    """One textured rectangle: world top-left corner, unit texture axes, extents, facing normal."""

    top_left: np.ndarray  # (3,) world, metres
    u_dir: np.ndarray  # (3,) world unit vector along texture columns
    v_dir: np.ndarray  # (3,) world unit vector along texture rows
    width_m: float
    height_m: float
    normal: np.ndarray  # (3,) world unit normal pointing to where the face is seen from


def _box_faces(center: np.ndarray, R: np.ndarray, size: np.ndarray, inward: bool) -> list[_FaceGeometry]:
    """The 6 faces of a box (centre (3,) world, R (3, 3) world_box, size (3,) metres), ordered
    2 * axis + side; ``inward`` for a room seen from inside. Texture columns run to the viewer's
    right and rows down (u x v = -normal), so photographs are never mirrored."""
    e = np.eye(3)
    faces = []
    for a in range(3):
        for side in (0, 1):
            n_out = e[a] * (1.0 if side else -1.0)
            n_view = -n_out if inward else n_out
            if a < 2:
                u_dir, v_dir = np.cross(e[2], n_view), -e[2]
            elif n_view[2] > 0:  # seen from above: upright for a viewer on the +y side
                u_dir, v_dir = -e[0], e[1]
            else:
                u_dir, v_dir = e[0], e[1]
            w = float(abs(u_dir @ size))
            h = float(abs(v_dir @ size))
            tl = n_out * size[a] / 2 - u_dir * w / 2 - v_dir * h / 2
            faces.append(_FaceGeometry(center + R @ tl, R @ u_dir, R @ v_dir, w, h, R @ n_view))
    return faces


def _pack_atlas(textures: list[np.ndarray], max_width: int = 4096) -> tuple[list[tuple[int, int]], np.ndarray]:
    """Shelf-pack textures ((h, w, 3) uint8) into one atlas with a replicated border around each.

    Returns the (x, y) atlas pixel of each texture's first texel and the atlas (H, W, 3) uint8.
    """
    import cv2

    order = sorted(range(len(textures)), key=lambda i: -textures[i].shape[0])
    offsets: list[tuple[int, int]] = [(0, 0)] * len(textures)
    x = y = shelf_h = 0
    width = 0
    for i in order:
        h, w = textures[i].shape[0] + 2 * _PAD, textures[i].shape[1] + 2 * _PAD
        if x + w > max_width and x > 0:
            x, y, shelf_h = 0, y + shelf_h, 0
        offsets[i] = (x + _PAD, y + _PAD)
        x += w
        shelf_h = max(shelf_h, h)
        width = max(width, x)
    atlas = np.zeros((y + shelf_h, width, 3), dtype=np.uint8)
    for i, tex in enumerate(textures):
        ax, ay = offsets[i]
        padded = cv2.copyMakeBorder(tex, _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REPLICATE)
        atlas[ay - _PAD : ay + tex.shape[0] + _PAD, ax - _PAD : ax + tex.shape[1] + _PAD] = padded
    return offsets, atlas


def _collage(rng: np.random.Generator, h: int, w: int, sources: list[np.ndarray], texel_m: float) -> np.ndarray:
    """A (h, w, 3) uint8 texture: multi-scale colour noise, then photo patches (large first, from
    8 cm to 80 cm, random crops, flips and tints) and random shapes, lightly blurred."""
    import cv2

    ppm = 1.0 / texel_m
    area_m2 = h * w * texel_m**2

    # Base: colour noise at 1 m, 30 cm and 8 cm scales, made at quarter resolution.
    hq, wq = max(2, h // 4), max(2, w // 4)
    base = np.empty((hq, wq, 3), dtype=np.float32)
    base[:] = rng.uniform(60, 190, 3).astype(np.float32)
    for cell_m, amp in ((1.0, 45.0), (0.3, 30.0), (0.08, 20.0)):
        base += amp * _smooth_noise(rng, hq, wq, 3, max(2, round(cell_m * ppm / 4)))
    canvas = cv2.resize(np.clip(base, 0, 255).astype(np.uint8), (w, h), interpolation=cv2.INTER_LINEAR)

    # Photo patches cover the surface about twice over; sides are log-uniform, so small ones
    # dominate in number and pile detail onto the big ones.
    lo, hi = 0.08, 0.8
    mean_area = (hi**2 - lo**2) / (2 * math.log(hi / lo))
    n = max(1, int(2.0 * area_m2 / mean_area))
    sides = np.sort(np.exp(rng.uniform(math.log(lo), math.log(hi), n)))[::-1]
    levels = np.arange(256, dtype=np.float32)[None, :, None]
    for side_m in sides:
        aspect = math.exp(rng.uniform(-0.5, 0.5))
        pw = max(3, int(side_m * math.sqrt(aspect) * ppm))
        ph = max(3, int(side_m / math.sqrt(aspect) * ppm))
        src = sources[int(rng.integers(len(sources)))]
        sh, sw = src.shape[:2]
        zoom = math.exp(rng.uniform(math.log(0.6), math.log(2.5)))  # source pixels per texel
        cw = max(4, min(sw, int(pw * zoom)))
        ch = max(4, min(sh, int(cw * ph / pw)))
        cw = max(4, min(sw, int(ch * pw / ph)))
        cy0, cx0 = int(rng.integers(sh - ch + 1)), int(rng.integers(sw - cw + 1))
        interp = cv2.INTER_AREA if pw < cw else cv2.INTER_LINEAR
        patch = cv2.resize(src[cy0 : cy0 + ch, cx0 : cx0 + cw], (pw, ph), interpolation=interp)
        flip = int(rng.integers(4))
        if flip < 3:
            patch = cv2.flip(patch, flip - 1)
        gain = rng.uniform(0.6, 1.4) * (1.0 + rng.uniform(-0.3, 0.3, 3))
        tint = levels * gain.astype(np.float32) + rng.uniform(-40, 40, 3).astype(np.float32)
        patch = cv2.LUT(patch, np.clip(tint, 0, 255).astype(np.uint8))
        y0, x0 = int(rng.integers(-ph // 2, h - ph // 2)), int(rng.integers(-pw // 2, w - pw // 2))
        ys, xs = max(0, y0), max(0, x0)
        ye, xe = min(h, y0 + ph), min(w, x0 + pw)
        if ye <= ys or xe <= xs:
            continue
        part = patch[ys - y0 : ye - y0, xs - x0 : xe - x0]
        if rng.random() < 0.25:
            canvas[ys:ye, xs:xe] = cv2.addWeighted(canvas[ys:ye, xs:xe], 0.5, part, 0.5, 0.0)
        else:
            canvas[ys:ye, xs:xe] = part

    # Random shapes: crisp, unique corners at every scale.
    for _ in range(int(6 * area_m2) + 1):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        cx, cy = int(rng.integers(w)), int(rng.integers(h))
        r = max(2, int(math.exp(rng.uniform(math.log(0.015), math.log(0.12))) * ppm))
        kind = int(rng.integers(4))
        if kind == 0:
            cv2.circle(canvas, (cx, cy), r, color, -1 if rng.random() < 0.6 else max(2, r // 5), cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(canvas, (cx - r, cy - r // 2), (cx + r, cy + r), color, -1 if rng.random() < 0.6 else max(2, r // 5), cv2.LINE_AA)
        elif kind == 2:
            pts = (np.array([cx, cy]) + rng.integers(-2 * r, 2 * r + 1, (2, 2))).astype(np.int32)
            cv2.line(canvas, tuple(int(v) for v in pts[0]), tuple(int(v) for v in pts[1]), color, max(2, r // 6), cv2.LINE_AA)
        else:
            pts = (np.array([cx, cy]) + rng.integers(-r, r + 1, (3, 2))).astype(np.int32)
            cv2.fillConvexPoly(canvas, pts, color, cv2.LINE_AA)
    return cv2.GaussianBlur(canvas, (0, 0), 0.6)


def _smooth_noise(rng: np.random.Generator, h: int, w: int, channels: int, cell: int) -> np.ndarray:
    """(h, w, channels) float32 noise of about unit amplitude, smooth over ``cell`` pixels
    (``channels`` == 1 gives (h, w))."""
    import cv2

    gh, gw = h // cell + 3, w // cell + 3
    coarse = rng.standard_normal((gh, gw, channels)).astype(np.float32)
    fine = cv2.resize(coarse, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
    fine = fine.reshape(gh * cell, gw * cell, channels)
    oy, ox = cell + int(rng.integers(cell)), cell + int(rng.integers(cell))
    out = fine[oy : oy + h, ox : ox + w]
    return out[:, :, 0] if channels == 1 else out


def _crop_to_aspect(img: np.ndarray, aspect: float) -> np.ndarray:
    """The central crop of ``img`` (h, w, 3) with width / height == ``aspect``."""
    h, w = img.shape[:2]
    if w / h > aspect:
        cw = max(1, round(h * aspect))
        x0 = (w - cw) // 2
        return np.ascontiguousarray(img[:, x0 : x0 + cw])
    ch = max(1, round(w / aspect))
    y0 = (h - ch) // 2
    return np.ascontiguousarray(img[y0 : y0 + ch])


@functools.lru_cache(maxsize=None)
def _photo(name: str, max_side: int | None = None) -> np.ndarray | None:
    """A scikit-image sample photograph as (h, w, 3) uint8 RGB, shrunk to at most ``max_side``
    pixels, or None if it is not shipped (read-only, cached)."""
    if max_side is not None:
        full = _photo(name)
        if full is None or max(full.shape[:2]) <= max_side:
            return full
        import cv2

        s = max_side / max(full.shape[:2])
        img = cv2.resize(full, (round(full.shape[1] * s), round(full.shape[0] * s)), interpolation=cv2.INTER_AREA)
        img.flags.writeable = False
        return img
    try:
        import skimage.data

        img = skimage.data.stereo_motorcycle()[0] if name == "motorcycle" else getattr(skimage.data, name)()
    except Exception as e:  # missing module, missing file or a download that is not allowed
        log.debug("scikit-image sample %r unavailable: %s", name, e)
        return None
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    elif img.dtype != np.uint8:
        img = np.clip(img.astype(np.float64) * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = np.ascontiguousarray(img[:, :, :3])
    img.flags.writeable = False
    return img


def _procedural_photo(rng: np.random.Generator, size: int = 320) -> np.ndarray:
    """A (size, size, 3) uint8 stand-in photograph: noise and shapes, for when none ship."""
    import cv2

    img = 128 + 60 * _smooth_noise(rng, size, size, 3, 40) + 30 * _smooth_noise(rng, size, size, 3, 8)
    img = np.clip(img, 0, 255).astype(np.uint8)
    for _ in range(40):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        p = rng.integers(0, size, 2)
        cv2.circle(img, (int(p[0]), int(p[1])), int(rng.integers(4, 40)), c, -1, cv2.LINE_AA)
    return img


def _trajectory_poses(name: str, n: int) -> np.ndarray:
    """(n, 4, 4) float64 ``T_world_cam`` of a built-in trajectory (see ``SyntheticScene``)."""
    s = np.arange(n, dtype=np.float64) / (n - 1)
    deg = math.radians
    if name == "loop":
        # Ellipse (2.0 m x 1.2 m, ~5.1 m long) at ~1.4 m, looking outward; everything is
        # periodic in the angle, so the last pose equals the first.
        th = 2 * np.pi * s
        pos = np.stack([1.0 * np.cos(th), 0.6 * np.sin(th), 1.4 + 0.08 * np.sin(2 * th)], axis=1)
        yaw = th + deg(4) * np.sin(2 * th)
        pitch = deg(-16) + deg(4) * np.sin(3 * th)
        roll = deg(2) * np.sin(2 * th + 1.0)
    elif name == "rotation":
        ph = 2 * np.pi * s
        pos = np.tile([0.3, -0.2, 1.4], (n, 1))
        yaw = deg(60) * np.sin(ph)
        pitch = deg(-10) + deg(5) * np.sin(2 * ph)
        roll = np.zeros(n)
    else:  # line: sideways along x, looking north at the motorcycle and the book
        pos = np.array([-1.2, -0.6, 1.35]) + s[:, None] * np.array([2.4, 0.6, 0.1])
        yaw = deg(80) + deg(20) * s
        pitch = deg(-10) + deg(3) * np.sin(2 * np.pi * s)
        roll = np.zeros(n)
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = _camera_rotation(yaw[i], pitch[i], roll[i])
        T[i, :3, 3] = pos[i]
    return T


def _camera_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R_world_cam (3, 3) of an OpenCV camera looking along heading ``yaw`` (radians from world
    +x toward +y), tilted up by ``pitch`` and rolled clockwise by ``roll`` about its view axis."""
    fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd], axis=1)
    c, s = math.cos(roll), math.sin(roll)
    return R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _int_option(name: str, value, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi], else ``DatasetError``."""
    try:
        if isinstance(value, bool) or float(value) != int(value):
            raise ValueError
        v = int(value)
    except (TypeError, ValueError, OverflowError):
        raise DatasetError(f"synthetic: option {name} must be an integer, got {value!r}") from None
    if not lo <= v <= hi:
        raise DatasetError(f"synthetic: option {name}={v} is out of range; expected {lo} to {hi}")
    return v


def _float_option(name: str, value) -> float:
    """``value`` as a finite float >= 0, else ``DatasetError``."""
    try:
        if isinstance(value, bool):
            raise ValueError
        v = float(value)
    except (TypeError, ValueError):
        raise DatasetError(f"synthetic: option {name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise DatasetError(f"synthetic: option {name}={v} must be finite and >= 0")
    return v
