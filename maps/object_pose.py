"""Object pose by registration to a model point cloud (seed 003's second stage).

Seed 003 detects an object with a CNN, then recovers its 6-DoF pose by registering the detected
region's 3D points to the object's model. Here the detected region is an instance of the semantic
map (its labelled map points) and the model is a point cloud of the class given by the user
(``SemanticConfig.object_models``: class name -> PLY/PCD file, in metres, in the model's frame).

The observed points are a partial crop (the sides a camera saw), so they are registered *to* the
model with open3d's point-to-point ICP: every observed point should find a model point, and the
fitness (the fraction that does within ``max_corr_m``) scores the result. The start is the
instance's box: its centre, and its axes turned by 0, 90, 180 and 270 degrees about the box's third
axis (up for upright boxes), since a box does not tell its front from its back; each start runs
coarse to fine (0.15, 0.05, ``max_corr_m``) and the start with the best fitness, then the lowest
RMSE, wins.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam.errors import ExportError


@dataclass
class ObjectPose:
    """T_world_model: (4, 4) float64 model frame to world. fitness: fraction of the instance's points
    with a model point within ``max_corr_m`` after registration. rmse_m: their RMS distance."""

    T_world_model: np.ndarray
    fitness: float
    rmse_m: float
    model: str

    def to_json(self) -> dict:
        return {"model": self.model, "T_world_model": [[float(v) for v in row] for row in self.T_world_model],
                "fitness": round(float(self.fitness), 4), "rmse_m": round(float(self.rmse_m), 5)}


def load_model_points(path: str | Path) -> np.ndarray:
    """(N, 3) float64 points of a PLY/PCD/XYZ model; raises ``ExportError`` naming the file."""
    import open3d as o3d

    p = Path(path).expanduser()
    if not p.is_file():
        raise ExportError(f"{p}: object model not found (expected a PLY/PCD point cloud in metres)")
    pts = np.asarray(o3d.io.read_point_cloud(str(p)).points, np.float64)
    if len(pts) < 10 or not np.all(np.isfinite(pts)):
        raise ExportError(f"{p}: object model has {len(pts)} finite points; expected a point cloud of at least 10")
    return pts


def register_to_model(points_world: np.ndarray, model_points: np.ndarray, center: np.ndarray, R_box: np.ndarray,
                      max_corr_m: float = 0.02, model_name: str = "") -> ObjectPose:
    """Pose of the model in the world from an instance's points (see the module docstring).

    points_world: (N, 3) float64 instance points. model_points: (M, 3) float64 model in its frame,
    centred near its origin. center (3,), R_box (3, 3): the instance's box.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_world, np.float64)))
    src = src.voxel_down_sample(max_corr_m / 2)  # legacy geometry: plain coordinates, no labels
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(model_points, np.float64)))
    model_center = np.asarray(model_points).mean(axis=0)
    best = None
    for k in range(4):
        a = k * np.pi / 2
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        R_wm = R_box @ Rz  # world <- model rotation hypothesis
        T = np.eye(4)  # model <- world
        T[:3, :3] = R_wm.T
        T[:3, 3] = model_center - R_wm.T @ center
        for corr in (0.15, 0.05, max_corr_m):
            T = reg.registration_icp(src, tgt, corr, T, reg.TransformationEstimationPointToPoint(),
                                     reg.ICPConvergenceCriteria(max_iteration=30)).transformation
        ev = reg.evaluate_registration(src, tgt, max_corr_m, T)
        key = (ev.fitness, -ev.inlier_rmse)
        if best is None or key > best[0]:
            best = (key, np.array(T), ev)
    _, T_model_world, ev = best
    return ObjectPose(np.linalg.inv(T_model_world), float(ev.fitness), float(ev.inlier_rmse), model_name)
