"""The back end: keyframes into the pose graph, verified loops into the graph, corrections back to the frontend.

Wiring (``app`` does this)::

    backend = Backend(BackendConfig(), system.frontend, encoder, on_record=results.append_loop)
    system.add_keyframe_listener(backend.on_keyframe, prepare=backend.prepare)  # the place descriptor lock-free
    for frame in dataset:
        result, depth = system.process(frame)
        backend.add_frame(result)              # for the corrected per-frame trajectory
    indices, poses = backend.trajectory()

Each keyframe enters the graph with an odometry factor from the previous one: the relative pose
the frontend tracked, measured against the previous keyframe as the frontend holds it now (after
any correction). ``LoopCloser`` proposes and verifies loops; a verified loop goes into the graph
(LM re-solve with pruning); if the graph keeps it, every keyframe takes its optimised pose through
``Frontend.apply_correction`` and its map points move with it. In Sim(3) mode a keyframe's scale
change also rescales its points about the keyframe, and the frontend's ``depth_scale`` follows
the newest keyframe's, so tracking continues in the corrected scale.
"""

from __future__ import annotations

import logging
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict

from slam.frontend import FrameResult, Frontend, Keyframe
from slam.loop_closing import LoopCandidate, LoopCloser, LoopClosingConfig, PlaceEncoder, loop_summary
from slam.pose_graph import PoseGraph, PoseGraphConfig, inv_sim, rigid
from slam.types import Frame

log = logging.getLogger(__name__)


class BackendConfig(BaseModel):
    """Pose graph and loop closing."""

    model_config = ConfigDict(extra="forbid")

    pose_graph: PoseGraphConfig = PoseGraphConfig()
    """The keyframe graph (mode se3 for metric depth, sim3 for learned depth)."""
    loop_closing: LoopClosingConfig = LoopClosingConfig()
    """Proposals and their verification."""


class Backend:
    """Owns the pose graph and the loop closer; a keyframe listener of ``SlamSystem`` (module docstring).

    Args:
        cfg: settings. frontend: the tracker whose keyframes and map are corrected.
        encoder: place encoder for loop proposals; None keeps the graph (odometry) without loops.
        on_record: called with each finished loop record (``slam.loop_closing.LOOP_RECORD_FIELDS``).
    """

    def __init__(self, cfg: BackendConfig, frontend: Frontend, encoder: PlaceEncoder | None = None,
                 on_record: Callable[[dict], None] | None = None):
        self.cfg, self.frontend = cfg, frontend
        self.graph = PoseGraph(cfg.pose_graph)
        self.mode = cfg.pose_graph.mode
        self.loop_closer = LoopCloser(cfg.loop_closing, frontend.camera, encoder, self.mode, on_record)
        self.loop_closer.map_points = frontend.map
        # On the listeners' thread the map lock is held; a loop candidate's verification reads no map
        # and gives it up (17 ms a candidate on KITTI 07, most keyframes have one). In sync mode a no-op.
        self.loop_closer.unlocked = lambda: self.frontend.lock.released()
        self.n_corrections = 0
        self.n_merges = 0
        # S_world_kf as the frontend holds each keyframe: its pose and the scale applied to its points.
        self._held: dict[int, np.ndarray] = {}
        self._unseen: dict[int, np.ndarray] = {}
        """Concurrent mode: S_world_kf of keyframes a correction moved before their listener reached
        the back end (``_apply_correction``); ``on_keyframe`` takes them over."""
        self._tracked: dict[int, np.ndarray] = {}
        self._frames: list[tuple[int, int, np.ndarray]] = []
        self._last_kf: int | None = None
        frontend.pose_listeners.append(self.on_poses_refined)

    @property
    def loop_records(self) -> list[dict]:
        return self.loop_closer.loop_records

    # ------------------------------------------------------------- events
    def prepare(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray | None) -> np.ndarray | None:
        """The keyframe listener's part without the map lock: the place descriptor of its image."""
        return self.loop_closer.encode(frame.rgb)

    def on_keyframe(self, kf: Keyframe, frame: Frame, depth_m: np.ndarray, desc: np.ndarray | None = None) -> None:
        """Keyframe listener: odometry factor, then loop proposals for this keyframe.

        depth_m: (H, W) float32 metres as the depth source gave it (the frontend's ``depth_scale``
        is applied here for the ICP clouds); desc: ``prepare``'s place descriptor (None: computed here).
        """
        T = kf.T_world_cam
        self._tracked[kf.id] = T.copy()
        S = self._unseen.pop(kf.id, T)  # as the frontend holds it (scaled by a correction that came first)
        if self._last_kf is None:
            self.graph.add_keyframe(kf.id, T)
        else:
            # After a global relocalisation the measured relative pose is the one to the keyframe
            # relocalised into (a loaded map's), not to the last keyframe before the gap.
            prev = self.frontend.relocalized_before(kf.id)
            if prev not in self._held:
                prev = self._last_kf
            if self.frontend.keyframes[prev].map_id != kf.map_id:
                # The first keyframe of a new map (after tracking loss): its own component, no odometry across the gap.
                self.graph.add_keyframe(kf.id, T, anchor=True)
            else:
                self.graph.add_keyframe(kf.id, T, T_prev_kf=inv_sim(self._held[prev]) @ S, prev_id=prev)
        self._held[kf.id] = S.copy()
        self._last_kf = kf.id
        depth = None
        if self.cfg.loop_closing.icp_refine and depth_m is not None:
            depth = depth_m * np.float32(self.frontend.depth_scale)
        for cand in self.loop_closer.process(kf, frame.rgb, self.frontend.keyframes, depth, desc):
            self.close_loop(cand)

    def on_poses_refined(self, T_world_kf: dict[int, np.ndarray]) -> None:
        """Local mapping moved keyframes (BA): hold their new poses, keeping each one's Sim(3) scale
        (also of keyframes a correction moved before they reached the back end)."""
        for k, T in T_world_kf.items():
            for held in (self._held, self._unseen):
                if k in held:
                    s = float(np.cbrt(np.linalg.det(held[k][:3, :3])))
                    S = T.copy()
                    S[:3, :3] *= s
                    held[k] = S

    def close_loop(self, cand: LoopCandidate) -> bool:
        """Add a verified loop to the graph, re-solve, and correct the frontend if the graph keeps it.

        The graph first takes the keyframe poses as local mapping left them: odometry measurements
        are re-measured between the held poses, so the loop correction keeps the BA's refinement.
        """
        row = cand.row
        kfs = self.frontend.keyframes
        map_q, map_m = kfs[cand.query_kf].map_id, kfs[cand.match_kf].map_id
        q_before = self._held[cand.query_kf].copy()
        merged = []
        if map_q != map_m:
            merged = self._move_map(map_q, cand)
        self.graph.reset_odometry(self._held)
        if merged:
            self.graph.reanchor(merged, self._held)
        edge = self.graph.add_loop(cand.match_kf, cand.query_kf, cand.S_match_query)
        row["chi2"] = edge.chi2
        if edge.active:
            if merged:
                # Map merging (ORB-SLAM3 Atlas, Campos et al. 2021, Sec. VI): the query's map joins the
                # match's, held from now on through the loop factor and optimised with it.
                self.graph.drop_priors(merged)
                for k in merged:
                    kfs[k].map_id = map_m
                if self.frontend.map_id == map_q:
                    self.frontend.map_id = map_m
                self.n_merges += 1
                row["detail"] = f"{row['detail']}; map {map_q} merged into map {map_m}"
                log.info("maps merged: map %d (%d keyframes) into map %d", map_q, len(merged), map_m)
            self._apply_correction()
            row["status"], row["reason"] = "accepted", "accepted"
            moved = float(np.linalg.norm(self._held[cand.query_kf][:3, 3] - q_before[:3, 3]))
            row["detail"] = f"{row['detail']}; query keyframe moved {moved:.3f} m"
            self.loop_closer.mark_accepted(cand.query_kf)
            log.info("loop closed: keyframe %d -> %d (%d inliers, moved %.3f m)", cand.query_kf, cand.match_kf,
                     row["n_inliers"], moved)
        else:
            row["status"], row["reason"], row["detail"] = "rejected", "pruned_by_graph", edge.pruned_reason or ""
            if merged:
                # The merge did not hold: the map goes back where it was, a map of its own again.
                self._move_map(map_q, LoopCandidate(cand.query_kf, cand.query_kf, inv_sim(self._held[cand.query_kf]) @ q_before))
                self.graph.reset_odometry(self._held)
                self.graph.reanchor(merged, self._held)
        self.loop_closer.record(row)
        return edge.active

    def add_frame(self, result: FrameResult) -> None:
        """Remember a tracked frame relative to the newest keyframe, for ``trajectory``."""
        kfs = self.frontend.keyframes
        if not kfs:
            return
        if result.keyframe_id is not None:
            self._frames.append((result.index, result.keyframe_id, np.eye(4)))
            return
        k = kfs[-1].id
        held = self._held_pose(k)
        self._frames.append((result.index, k, inv_sim(held) @ result.T_world_cam))

    # ------------------------------------------------------------- results
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Every frame given to ``add_frame`` with the corrections so far: (indices (N,) int64, T_world_cam (N, 4, 4) float64)."""
        idx = np.array([f[0] for f in self._frames], np.int64)
        # A keyframe the back end has not seen yet (concurrent mode: its listener is still queued)
        # is where the frontend holds it.
        poses = np.array([rigid(self._held_pose(k) @ rel) for _, k, rel in self._frames]).reshape(-1, 4, 4)
        return idx, poses

    def keyframe_poses(self, tracked: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(frame indices (K,), T_world_kf (K, 4, 4)) of the keyframes, as corrected, or as first tracked."""
        kfs = self.frontend.keyframes
        src = self._tracked if tracked else {kf.id: kf.T_world_cam for kf in kfs}
        return (np.array([kf.frame_index for kf in kfs], np.int64),
                np.array([src[kf.id] for kf in kfs]).reshape(-1, 4, 4))

    def summary(self) -> dict:
        """Loop counts (proposed / accepted / rejected by reason), graph size and corrections, for ``metrics.json``."""
        res = self.graph.last_result
        return {
            **loop_summary(self.loop_records),
            "keyframes_in_graph": len(self.graph),
            "loop_factors_active": len(self.graph.active_loops),
            "loop_factors_pruned": len(self.graph.loops) - len(self.graph.active_loops),
            "corrections": self.n_corrections,
            "maps_merged": self.n_merges,
            "maps": len({kf.map_id for kf in self.frontend.keyframes}),
            "last_solve_ms": None if res is None else res.time_ms,
        }

    # ------------------------------------------------------------- saving and loading
    def state(self) -> dict:
        """What a saved map needs (``maps.map_file``): the pose graph's ``state()``, and per keyframe in
        the graph ids (K,) int64, held (K, 4, 4) S_world_kf as the frontend holds it, tracked (K, 4, 4)
        T_world_kf as first tracked; last_kf."""
        ids = sorted(self._held)
        return {"graph": self.graph.state(), "ids": np.asarray(ids, np.int64),
                "held": np.array([self._held[k] for k in ids]).reshape(-1, 4, 4),
                "tracked": np.array([self._tracked.get(k, self._held[k]) for k in ids]).reshape(-1, 4, 4),
                "last_kf": -1 if self._last_kf is None else int(self._last_kf)}

    def load_state(self, state: dict) -> None:
        """Continue from a saved ``state`` whose keyframes the frontend already holds: the graph with
        its loop factors, the held poses, and loop closing's view of the keyframes' points."""
        self.graph = PoseGraph.from_state(state["graph"], self.graph.cfg)
        ids = state["ids"].tolist()
        self._held = {k: S.copy() for k, S in zip(ids, state["held"])}
        self._tracked = {k: T.copy() for k, T in zip(ids, state["tracked"])}
        self._last_kf = None if int(state["last_kf"]) < 0 else int(state["last_kf"])
        for kf in self.frontend.keyframes:
            self.loop_closer.remember(kf)

    # ------------------------------------------------------------- internals
    def _move_map(self, map_id: int, cand: LoopCandidate) -> list[int]:
        """Move every keyframe of map ``map_id`` (and its points) by the verified loop's transform into
        the match's map frame: S_world_query becomes S_world_match S_match_query. Returns the keyframe ids moved."""
        D = self._held[cand.match_kf] @ cand.S_match_query @ inv_sim(self._held[cand.query_kf])
        if self.mode == "se3":
            D = rigid(D)
        s = float(np.cbrt(np.linalg.det(D[:3, :3])))
        ids = [k for k in self._held if self.frontend.keyframes[k].map_id == map_id]
        moved = {k: D @ self._held[k] for k in ids}
        self.frontend.apply_correction({k: rigid(S) for k, S in moved.items()},
                                       {k: s for k in ids} if self.mode == "sim3" else None)
        self._held.update(moved)
        return ids

    def _held_pose(self, k: int) -> np.ndarray:
        """S_world_kf of keyframe ``k`` as the frontend holds it, also before its listener reached the back end."""
        return self._held.get(k, self._unseen.get(k, self.frontend.keyframes[k].T_world_cam))

    def _correct_unseen(self, S: dict[int, np.ndarray], poses: dict, scales: dict) -> None:
        """Concurrent mode: keyframes the tracker made after the newest one the back end has (their
        listener is still queued) move with it, by its correction D = S_new S_old^-1, so the map
        and the tracker stay in one frame (ORB-SLAM's loop closing corrects the current keyframe's
        neighbourhood and the tracker with it). Without this, the tracker and its newest points stay
        where they were while the rest of the map moves (the demo's loop, concurrent, was found
        with one keyframe still queued for the back end)."""
        last = self._last_kf
        if last is None or last not in S:
            return
        kfs = self.frontend.keyframes
        D = S[last] @ inv_sim(self._held[last])
        for kf in kfs[last + 1:]:
            if kf.id in self._held or kf.map_id != kfs[last].map_id:
                continue
            S_old = self._unseen.get(kf.id, kf.T_world_cam)
            S_new = self._unseen[kf.id] = D @ S_old
            poses[kf.id] = rigid(S_new)
            scales[kf.id] = float(np.cbrt(np.linalg.det(S_new[:3, :3]) / np.linalg.det(S_old[:3, :3])))

    def _apply_correction(self) -> None:
        S = self.graph.similarities()
        poses, scales = {}, {}
        for k, S_k in S.items():
            if k not in self._held:
                continue
            s_new = float(np.cbrt(np.linalg.det(S_k[:3, :3])))
            s_old = float(np.cbrt(np.linalg.det(self._held[k][:3, :3])))
            poses[k] = rigid(S_k)
            scales[k] = s_new / s_old
        self._correct_unseen(S, poses, scales)
        self.frontend.apply_correction(poses, scales if self.mode == "sim3" else None)
        self._held = {k: S[k].copy() for k in self._held}
        self.n_corrections += 1
