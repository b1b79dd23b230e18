"""Exports of a results folder: labelled point clouds (PLY, PCD), objects (JSON), a COLMAP model.

``export(result_dir, fmt)`` reads only the results folder, so it works without re-running:

- ``map_points.npz`` (the run loop): xyz, rgb, point_id of the live map points;
- ``semantic_points.npz``, ``objects.json``, ``camera.json``, ``observations.npz`` (the semantic map,
  ``SemanticMap.write`` and ``write_observations``);
- ``keyframes.csv`` (the run loop): keyframe poses ``T_world_cam`` as tx ty tz qx qy qz qw.

PLY and PCD carry x y z, rgb, label, confidence and instance per point (open3d's tensor I/O) and
the label-name table twice: as header comments and in a ``<file>.labels.json`` sidecar. Points
without semantic data get label 0 (background), confidence 0 and instance -1.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from scipy.spatial.transform import Rotation

from slam.errors import ExportError, OutputError
from slam.files import atomic_write_text, describe_os_error
from slam.labels import BACKGROUND

log = logging.getLogger(__name__)

FORMATS = ("ply", "pcd", "objects", "colmap")

COLMAP_FILES = ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin")
"""What a binary COLMAP model folder holds; an export replaces these and touches nothing else."""


class ModelPoseRecord(BaseModel):
    """An object's pose by ICP to its class's model point cloud."""

    model_config = ConfigDict(extra="forbid")

    model: str
    T_world_model: list[list[float]] = Field(min_length=4, max_length=4)
    fitness: float = Field(ge=0, le=1)
    rmse_m: float = Field(ge=0)


class ObjectRecord(BaseModel):
    """One object in ``objects.json``."""

    model_config = ConfigDict(extra="forbid")

    instance_id: int = Field(ge=1)
    class_: str = Field(alias="class")
    score: float = Field(ge=0, le=1)
    """Mean score of the detections that support the object."""
    label_confidence: float = Field(ge=0, le=1)
    """Mean fused probability of the class over the object's points."""
    center_world: list[float] = Field(min_length=3, max_length=3)
    """Box centre, world metres."""
    size_m: list[float] = Field(min_length=3, max_length=3)
    """Box extents along the columns of ``R_world_obj``."""
    R_world_obj: list[list[float]] = Field(min_length=3, max_length=3)
    """Box rotation (3x3, rows), columns are the box axes in the world."""
    n_points: int = Field(ge=1)
    keyframes: list[int]
    """Keyframes whose detections of the class contain the object's points."""
    support_extension_m: float = Field(0.0, ge=0)
    """How far the box reaches below the observed points, down to the surface it rests on."""
    model_pose: ModelPoseRecord | None = None
    """Present when ``semantic.object_models`` has a model of the class."""


class ObjectsFile(BaseModel):
    """The schema of ``objects.json``."""

    model_config = ConfigDict(extra="forbid")

    detector: str
    oracle: bool
    """True when labels come from ground-truth annotations (a stand-in, not a detector)."""
    note: str | None = None
    label_names: list[str]
    objects: list[ObjectRecord]


def load_objects(path: str | Path) -> ObjectsFile:
    """Read and validate an ``objects.json`` (a file or a results folder)."""
    p = Path(path)
    p = p / "objects.json" if p.is_dir() else p
    if not p.is_file():
        raise ExportError(f"{p}: no objects.json (the run had no semantic map)")
    try:
        return ObjectsFile.model_validate(json.loads(p.read_text()))
    except (ValidationError, json.JSONDecodeError) as e:
        raise ExportError(f"{p}: not a valid objects.json ({str(e).splitlines()[0]})") from None


def load_semantic_cloud(result_dir: str | Path) -> dict[str, np.ndarray | list[str]]:
    """The labelled map of a results folder.

    Returns xyz (N, 3) float64 world metres, rgb (N, 3) uint8, point_id (N,) int64, label (N,)
    int32 (index into label_names; 0 = background), confidence (N,) float32, instance (N,) int32
    (-1 = none), label_names list.
    """
    d = Path(result_dir)
    mp_path = d / "map_points.npz"
    if not mp_path.is_file():
        raise ExportError(f"{d}: no map_points.npz (not a semslam results folder?)")
    mp = _load_npz(mp_path, ("xyz", "rgb"))
    xyz, rgb = mp["xyz"].astype(np.float64), mp["rgb"].astype(np.uint8)
    pid = mp["point_id"].astype(np.int64) if "point_id" in mp else np.arange(len(xyz), dtype=np.int64)
    n = len(xyz)
    out = {"xyz": xyz, "rgb": rgb, "point_id": pid, "label": np.zeros(n, np.int32),
           "confidence": np.zeros(n, np.float32), "instance": np.full(n, -1, np.int32), "label_names": [BACKGROUND]}
    sp_path = d / "semantic_points.npz"
    if sp_path.is_file():
        sp = _load_npz(sp_path, ("point_id", "label", "confidence", "instance", "label_names"))
        out["label_names"] = [str(s) for s in sp["label_names"]]
        order = np.argsort(sp["point_id"])
        sid = sp["point_id"][order]
        pos = np.clip(np.searchsorted(sid, pid), 0, max(len(sid) - 1, 0))
        hit = (sid[pos] == pid) if len(sid) else np.zeros(n, bool)
        for k in ("label", "confidence", "instance"):
            out[k][hit] = sp[k][order][pos[hit]]
    else:
        log.warning("%s: no semantic_points.npz; exporting the map without labels", d)
    return out


def export(result_dir: str | Path, fmt: Literal["ply", "pcd", "objects", "colmap"], out: str | Path | None = None) -> Path:
    """Export a results folder; returns the written path.

    fmt: ``ply`` / ``pcd`` (labelled point cloud, default ``<result_dir>/semantic_map.<fmt>``),
    ``objects`` (validated ``objects.json`` copy, default ``<result_dir>/objects_export.json``),
    ``colmap`` (binary COLMAP model, default folder ``<result_dir>/colmap``).
    """
    d = Path(result_dir)
    if not d.is_dir():
        raise ExportError(f"{d}: results folder not found")
    if fmt in ("ply", "pcd", "objects") and out is not None and Path(out).is_dir():
        raise ExportError(f"--out {out}: is a folder; the {fmt} export writes one file (give its path)")
    if fmt in ("ply", "pcd"):
        return export_point_cloud(d, Path(out) if out else d / f"semantic_map.{fmt}")
    if fmt == "objects":
        dst = Path(out) if out else d / "objects_export.json"
        objs = load_objects(d)
        _make_parent(dst)
        atomic_write_text(dst, json.dumps(objs.model_dump(by_alias=True, exclude_none=True), indent=1))
        return dst
    if fmt == "colmap":
        return export_colmap(d, Path(out) if out else d / "colmap")
    raise ExportError(f"unknown export format {fmt!r}; expected one of {', '.join(FORMATS)}")


def export_point_cloud(result_dir: Path, path: Path) -> Path:
    """PLY or PCD (by suffix) with positions, colors, label, confidence and instance, plus the label table."""
    import open3d as o3d

    cloud = load_semantic_cloud(result_dir)
    _make_parent(path)
    o3c = o3d.core
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3c.Tensor(cloud["xyz"].astype(np.float32))
    pc.point.colors = o3c.Tensor(cloud["rgb"].astype(np.uint8))
    pc.point.label = o3c.Tensor(cloud["label"].astype(np.int32).reshape(-1, 1))
    pc.point.confidence = o3c.Tensor(cloud["confidence"].astype(np.float32).reshape(-1, 1))
    pc.point.instance = o3c.Tensor(cloud["instance"].astype(np.int32).reshape(-1, 1))
    # Written under a temporary name, labelled, then renamed: an existing file is replaced only when the new one is whole.
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        if not o3d.t.io.write_point_cloud(str(tmp), pc, write_ascii=False):
            raise ExportError(f"{path}: open3d could not write the point cloud")
        names = cloud["label_names"]
        _add_label_comments(tmp, names)
        os.replace(tmp, path)
    except OSError as e:
        raise OutputError(f"{path}: cannot write ({describe_os_error(e)})") from None
    finally:
        tmp.unlink(missing_ok=True)
    sidecar = path.with_name(path.name + ".labels.json")
    atomic_write_text(sidecar, json.dumps({"label_names": names, "background": 0, "no_instance": -1,
                                   "fields": ["x", "y", "z", "rgb", "label", "confidence", "instance"]}, indent=1))
    return path


def _add_label_comments(path: Path, names: list[str]) -> None:
    """Insert the label table into the text header (``comment label <i> <name>`` / ``# label <i> <name>``)."""
    raw = path.read_bytes()
    if path.suffix.lower() == ".ply":
        marker = b"end_header\n"
        prefix = b"comment "
    else:
        marker = b"\nVERSION"
        prefix = b"# "
    i = raw.find(marker)
    if i < 0:
        return
    lines = b"".join(prefix + f"label {k} {n}".encode() + b"\n" for k, n in enumerate(names))
    if path.suffix.lower() == ".ply":
        raw = raw[:i] + lines + raw[i:]
    else:
        raw = raw[: i + 1] + lines + raw[i + 1:]
    path.write_bytes(raw)


def read_keyframes_csv(path: Path) -> list[tuple[int, int, np.ndarray]]:
    """Rows of ``keyframes.csv`` as (kf_id, frame_index, T_world_cam (4, 4) float64)."""
    rows = []
    with open(path, newline="") as f:
        for n, r in enumerate(csv.DictReader(f), start=2):
            try:
                T = np.eye(4)
                T[:3, :3] = Rotation.from_quat([float(r["qx"]), float(r["qy"]), float(r["qz"]), float(r["qw"])]).as_matrix()
                T[:3, 3] = [float(r["tx"]), float(r["ty"]), float(r["tz"])]
                rows.append((int(r["kf_id"]), int(r["frame_index"]), T))
            except (KeyError, TypeError, ValueError) as e:
                raise ExportError(f"{path}: line {n} is not a keyframe row ({type(e).__name__}: {e}); "
                                  "expected kf_id, frame_index, timestamp_s, tx ty tz qx qy qz qw") from None
    return rows


def export_colmap(result_dir: Path, out_dir: Path, min_track_length: int = 2) -> Path:
    """A binary COLMAP model (cameras, rigs, frames, images, points3D) of the keyframes and map.

    One PINHOLE camera (the undistorted intrinsics the tracker works in), one image per keyframe
    named ``<frame_index:06d>.png`` with ``cam_from_world = inverse(T_world_cam)``, its keypoints
    as points2D, and every live map point observed at least ``min_track_length`` times as a 3D
    point with its colour and track. Needs ``camera.json`` and ``observations.npz``.
    """
    import pycolmap

    d = result_dir
    for name in ("camera.json", "observations.npz", "keyframes.csv", "map_points.npz"):
        if not (d / name).is_file():
            raise ExportError(f"{d}: no {name}; COLMAP export needs the semantic map's camera.json and observations.npz")
    try:
        cam = json.loads((d / "camera.json").read_text())
        K = np.asarray(cam["K"], np.float64).reshape(3, 3)
        int(cam["width"]), int(cam["height"])
    except (ValueError, KeyError, TypeError) as e:
        raise ExportError(f"{d / 'camera.json'}: not a camera file ({type(e).__name__}); expected K, width, height") from None
    kfs = read_keyframes_csv(d / "keyframes.csv")
    obs = _load_npz(d / "observations.npz", ("kf_id", "point_id", "u", "v"))
    mp = _load_npz(d / "map_points.npz", ("xyz", "rgb", "point_id"))
    pid_map = mp["point_id"].astype(np.int64)
    xyz, rgb = mp["xyz"], mp["rgb"]

    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=int(cam["width"]), height=int(cam["height"]),
                             params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=1)
    rec.add_camera_with_trivial_rig(camera)

    # Observations of live points only, grouped per keyframe; a point's track lists (image, point2D index).
    alive = np.isin(obs["point_id"], pid_map)
    kf_id, pid, u, v = obs["kf_id"][alive], obs["point_id"][alive], obs["u"][alive], obs["v"][alive]
    ids, counts = np.unique(pid, return_counts=True)
    keep_pts = set(ids[counts >= min_track_length].tolist())
    tracks: dict[int, list] = {}
    known_kf = {k for k, _, _ in kfs}
    for k, frame_index, T_world_cam in kfs:
        sel = np.nonzero(kf_id == k)[0]
        image_id = k + 1
        pts2d = np.stack([u[sel], v[sel]], axis=1) if len(sel) else np.zeros((0, 2))
        image = pycolmap.Image(name=f"{frame_index:06d}.png", keypoints=pts2d, camera_id=1, image_id=image_id)
        T_cam_world = np.linalg.inv(T_world_cam)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(T_cam_world[:3, :4]))
        seen: set[int] = set()
        for j, p in enumerate(pid[sel].tolist()):
            if p in keep_pts and p not in seen:  # one observation per point and image
                seen.add(p)
                tracks.setdefault(p, []).append(pycolmap.TrackElement(image_id, j))
    missing = set(np.unique(kf_id).tolist()) - known_kf
    if missing:
        log.warning("observations of %d keyframes missing from keyframes.csv were skipped", len(missing))
    row = {int(p): i for i, p in enumerate(pid_map)}
    for p, elems in tracks.items():
        if len(elems) < min_track_length:
            continue
        i = row[p]
        rec.add_point3D(xyz[i].astype(np.float64), pycolmap.Track(elems), rgb[i].astype(np.uint8))
    rec.update_point_3d_errors()
    _write_colmap_model(rec, out_dir)
    log.info("COLMAP model: %d images, %d points3D -> %s", rec.num_reg_images(), rec.num_points3D(), out_dir)
    return out_dir


def _make_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot create its folder ({describe_os_error(e)})") from None


def _write_colmap_model(rec, out_dir: Path) -> None:
    """Write ``rec`` into ``out_dir`` without deleting anything: the folder must be new, empty or an
    earlier COLMAP model (whose model files are replaced, each by rename); anything else is refused."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"--out {out_dir}: is a file; the COLMAP export writes a folder")
    if out_dir.is_dir():
        foreign = sorted(p.name for p in out_dir.iterdir() if p.name not in COLMAP_FILES)
        if foreign:
            listed = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
            raise ExportError(f"--out {out_dir}: the folder holds other files ({listed}); expected a new or empty folder, "
                              "or an earlier COLMAP export (nothing is deleted)")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".colmap.", dir=out_dir))
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write the COLMAP model ({describe_os_error(e)})") from None
    try:
        rec.write(str(tmp))
        for p in sorted(tmp.iterdir()):
            os.replace(p, out_dir / p.name)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot write the COLMAP model ({describe_os_error(e)})") from None
    finally:
        if tmp.is_dir():
            for p in tmp.iterdir():
                p.unlink(missing_ok=True)
            tmp.rmdir()


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The arrays ``keys`` of the ``.npz`` file ``path`` (others too); ``ExportError`` when it does not read."""
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 (numpy and zipfile raise many kinds for a damaged file)
        raise ExportError(f"{path}: not a readable .npz ({type(e).__name__}); expected a file a semslam run wrote") from None
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ExportError(f"{path}: lacks {', '.join(missing)}; expected a file a semslam run wrote")
    return arrays
