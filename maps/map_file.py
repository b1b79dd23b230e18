"""The saved map: one versioned file that restores a system able to track, close loops and keep mapping.

Why numpy's ``.npz`` (a zip of ``.npy`` arrays) and not SQLite: the map is a few dozen large
arrays (keypoints, descriptors, point positions, observations, place vectors) that are always
written and read whole; ``np.load`` reads each without per-row decoding, the file is one zip
that any numpy opens (``np.load(path)``), and one file is replaced atomically (temporary file +
rename) so a crash or kill leaves the old map or the new one, never half of either. SQLite's
strength, small updates and queries in place, is not how a map is used. The structured parts
(schema, camera, counts, labels, objects) are one JSON document stored inside the zip.

Schema ``semslam-map``, version 1 (``SCHEMA_VERSION``). A reader refuses a file without the
``manifest`` entry (another kind of file), a truncated or corrupt zip, and a schema version it
does not know (newer: update semslam), each with one line. Entries (``K`` keyframes, ``N``
keypoints over all keyframes, ``M`` map points, ``O`` observations; poses ``T_world_cam``
(4, 4) float64 metres, world = the first session's first camera):

==================  ============================================================================
``manifest``        (B,) uint8, UTF-8 JSON: ``format`` "semslam-map", ``schema_version``, ``created``,
                    ``semslam_version``, ``camera`` (K, width, height, dist, baseline_m),
                    ``depth_source`` (stereo / sensor / net / none), ``graph_mode`` (se3 / sim3),
                    ``depth_scale``, ``dataset``, ``counts``, ``maps`` (per map id: keyframes),
                    ``place_db`` (encoder class, storage), ``semantic`` (label names, detector,
                    detections per keyframe) or null, ``objects`` (as ``objects.json``), ``sessions``
``kf.*``            id (K,) int64 (= position), map_id (K,) int64, frame_index (K,), timestamp_s (K,),
                    T_world_cam (K, 4, 4), culled (K,) bool, parent (K,) (-1 none),
                    T_parent_kf (K, 4, 4), offset (K + 1,) into the keypoint arrays
``feat.*``          uv (N, 2) float64 undistorted px, uv_raw (N, 2) float32 px, octave (N,) int8,
                    desc (N, 32) uint8 ORB, depth_m (N,) float32 (0 none), xyz_cam (N, 3) float64,
                    point_id (N,) int64 map point of each keypoint (-1 none)
``pt.*``            xyz (M, 3) float64, desc (M, 32) uint8, normal (M, 3), weight (M,), ref_kf (M,),
                    last_kf (M,), n_visible (M,), n_found (M,), alive (M,) bool, color (M, 3) uint8
``obs.*``           point (O,), kf (O,), kp (O,) int64: point ``point`` is seen by keyframe ``kf`` at keypoint ``kp``
``covis``           (E, 3) int64 covisibility edges (i, j, shared points), (i, i, 0) for a lone keyframe
``pg.*``            the pose graph (``PoseGraph.state``): ids, values (S_world_kf), prior_ids, priors,
                    edge ij, T, sqrt_info, kind (0 odometry / 1 loop), active, chi2
``bk.*``            back end: ids, held (S_world_kf as the frontend holds it), tracked, last_kf
``place.*``         the place database (``PlaceMemory``): ids (P,) int64; sparse storage (BoW):
                    offset (P + 1,), index (nnz,) int32, value (nnz,) float32, dim; dense: dense (P, ...) float32
``sem.*``           semantic evidence (``SemanticMap.state``): the (M, C + 1) float32 nats as non-zero
                    triples evidence_point (Z,) int64, evidence_class (Z,) int16, evidence_value
                    (Z,) float32 and evidence_shape (2,); n_seen, n_in_box, n_gated, obs_point, obs_det, det_kf, det_label, det_score, det_cut
==================  ============================================================================

Objects are not stored as truth: they are re-clustered from the evidence on load (the
``objects`` snapshot in the manifest is for readers such as ``semslam maps info``).
"""

from __future__ import annotations

import datetime as dt
import io
import json
import logging
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam.errors import MapError
from slam.features import Features
from slam.files import atomic_write_bytes
from slam.map import Keyframe

log = logging.getLogger(__name__)

FORMAT = "semslam-map"
SCHEMA_VERSION = 1
MAP_FILE = "map.npz"


@dataclass
class SavedMap:
    """A map file as read: ``manifest`` (the JSON document) and ``arrays`` (entry name -> array)."""

    path: Path
    manifest: dict
    arrays: dict[str, np.ndarray]
    load_ms: float = 0.0


# ----------------------------------------------------------------------------- writing


def map_contents(system, backend, semantic=None, dataset: dict | None = None,
                 sessions: list[dict] | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """(manifest, arrays) of the running system's map (module docstring for each entry).

    system: ``slam.system.SlamSystem``; backend: ``slam.backend.Backend``; semantic:
    ``maps.semantic_map.SemanticMap`` or None.
    """
    fe = system.frontend
    kfs, mp = fe.keyframes, fe.map
    K = len(kfs)
    a: dict[str, np.ndarray] = {}
    a["kf.id"] = np.array([kf.id for kf in kfs], np.int64)
    a["kf.map_id"] = np.array([kf.map_id for kf in kfs], np.int64)
    a["kf.frame_index"] = np.array([kf.frame_index for kf in kfs], np.int64)
    a["kf.timestamp_s"] = np.array([kf.timestamp_s for kf in kfs], np.float64)
    a["kf.T_world_cam"] = np.array([kf.T_world_cam for kf in kfs]).reshape(-1, 4, 4)
    a["kf.culled"] = np.array([kf.culled for kf in kfs], bool)
    a["kf.parent"] = np.array([-1 if kf.parent is None else kf.parent for kf in kfs], np.int64)
    a["kf.T_parent_kf"] = np.array([np.eye(4) if kf.T_parent_kf is None else kf.T_parent_kf for kf in kfs]).reshape(-1, 4, 4)
    a["kf.offset"] = np.r_[0, np.cumsum([len(kf.features) for kf in kfs])].astype(np.int64)

    def cat(get, shape, dtype):
        parts = [np.asarray(get(kf), dtype).reshape((-1, *shape)) for kf in kfs]
        return np.concatenate(parts) if parts else np.zeros((0, *shape), dtype)

    a["feat.uv"] = cat(lambda k: k.features.uv, (2,), np.float64)
    a["feat.uv_raw"] = cat(lambda k: k.features.uv_raw, (2,), np.float32)
    a["feat.octave"] = cat(lambda k: k.features.octave, (), np.int8)
    a["feat.desc"] = cat(lambda k: k.features.desc, (32,), np.uint8)
    a["feat.depth_m"] = cat(lambda k: k.features.depth_m, (), np.float32)
    a["feat.xyz_cam"] = cat(lambda k: k.features.xyz_cam, (3,), np.float64)
    a["feat.point_id"] = cat(lambda k: k.point_ids, (), np.int64)

    for name in ("xyz", "desc", "normal", "weight", "ref_kf", "last_kf", "n_visible", "n_found", "alive", "color"):
        a[f"pt.{name}"] = np.asarray(getattr(mp, name))
    n_obs = np.fromiter((len(o) for o in mp.obs), np.int64, len(mp.obs))
    a["obs.point"] = np.repeat(np.arange(len(mp.obs), dtype=np.int64), n_obs)
    a["obs.kf"] = np.fromiter((k for o in mp.obs for k in o), np.int64, int(n_obs.sum()))
    a["obs.kp"] = np.fromiter((v for o in mp.obs for v in o.values()), np.int64, int(n_obs.sum()))
    a["covis"] = fe.mapper.covis.edges()

    bk = backend.state()
    for k, v in bk.pop("graph").items():
        a[f"pg.{k}"] = v
    for k, v in bk.items():
        a[f"bk.{k}"] = np.asarray(v)

    places = backend.loop_closer.encoder
    place_meta = None
    if places is not None and hasattr(places, "descriptors"):
        place_meta = {"encoder": places.kind, "storage": "none"}
        a["place.ids"] = np.asarray(places.ids, np.int64)
        descs = places.descriptors
        if descs:
            flat = [np.asarray(d, np.float32) for d in descs]
            sparse = all(d.ndim == 1 for d in flat) and len({len(d) for d in flat}) == 1 \
                and np.mean([np.count_nonzero(d) / max(len(d), 1) for d in flat]) < 0.2
            if sparse:
                nz = [np.nonzero(d)[0] for d in flat]
                a["place.offset"] = np.r_[0, np.cumsum([len(i) for i in nz])].astype(np.int64)
                a["place.index"] = np.concatenate(nz).astype(np.int32)
                a["place.value"] = np.concatenate([d[i] for d, i in zip(flat, nz)]).astype(np.float32)
                a["place.dim"] = np.array(len(flat[0]), np.int64)
                place_meta["storage"] = "sparse"
            else:
                a["place.dense"] = np.stack(flat)
                place_meta["storage"] = "dense"

    sem_meta, objects = None, []
    if semantic is not None:
        arrays, sem_meta = semantic.state()
        # The evidence is mostly zeros (a point meets few classes): stored as (point, class, nats) triples.
        ev = arrays.pop("evidence")
        r, c = np.nonzero(ev)
        a["sem.evidence_point"], a["sem.evidence_class"] = r.astype(np.int64), c.astype(np.int16)
        a["sem.evidence_value"], a["sem.evidence_shape"] = ev[r, c].astype(np.float32), np.array(ev.shape, np.int64)
        for k, v in arrays.items():
            a[f"sem.{k}"] = v
        objects = [o.to_json() for o in semantic.objects]

    ids = a["kf.map_id"]
    manifest = {
        "format": FORMAT, "schema_version": SCHEMA_VERSION,
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "semslam_version": _version(),
        "camera": {"K": system.camera.K.tolist(), "width": int(system.camera.width), "height": int(system.camera.height),
                   "dist": np.asarray(system.camera.dist, np.float64).tolist(), "baseline_m": system.camera.baseline_m},
        "depth_source": system.cfg.depth.source, "graph_mode": backend.mode, "depth_scale": float(fe.depth_scale),
        "dataset": dataset or {},
        "counts": {"keyframes": K, "keyframes_culled": int(a["kf.culled"].sum()), "keypoints": int(a["kf.offset"][-1]),
                   "map_points": len(mp), "map_points_alive": int(mp.alive.sum()), "observations": int(n_obs.sum()),
                   "covisibility_edges": int((a["covis"][:, 0] != a["covis"][:, 1]).sum()),
                   "pose_graph_edges": int(len(a["pg.ij"])), "loop_factors": int(a["pg.kind"].sum()),
                   "loop_factors_active": int((a["pg.kind"].astype(bool) & a["pg.active"]).sum()),
                   "place_vectors": int(len(a.get("place.ids", ()))), "objects": len(objects)},
        "maps": [{"id": int(m), "keyframes": int((ids == m).sum())} for m in np.unique(ids)],
        "place_db": place_meta, "semantic": sem_meta, "objects": objects, "sessions": sessions or [],
    }
    return manifest, a


def save_map(path: str | Path, manifest: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``manifest`` + ``arrays`` as one map file, atomically (temporary file + rename)."""
    buf = io.BytesIO()
    np.savez(buf, manifest=np.frombuffer(json.dumps(manifest).encode(), np.uint8), **arrays)
    return atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------- reading


def resolve_map_path(path: str | Path) -> Path:
    """A map file, or a results folder holding ``map.npz``."""
    p = Path(path).expanduser()
    if p.is_dir():
        p = p / MAP_FILE
    if not p.is_file():
        raise MapError(f"{p}: no such map file; expected the {MAP_FILE} of a results folder (semslam run writes one)")
    return p


def read_map(path: str | Path) -> SavedMap:
    """Read and check a map file; every failure is one ``MapError`` line naming the file."""
    p = resolve_map_path(path)
    t0 = time.perf_counter()
    expected = f"expected a {FORMAT} file ({MAP_FILE} of a results folder)"
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise MapError(f"{p}: cannot read it ({_short(e)})") from None
    if head[:2] != b"PK":
        kind = "empty" if not head else ("a numpy array" if head.startswith(b"\x93NUM") else "not a zip archive")
        raise MapError(f"{p}: not a map ({kind}); {expected}")
    try:
        z = np.load(p, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise MapError(f"{p}: not a readable map, the zip is truncated or damaged ({_short(e)}); {expected}") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise MapError(f"{p}: a single numpy array, not a map; {expected}")
    with z:
        if "manifest" not in z.files:
            shown = ", ".join(z.files[:4]) + (", ..." if len(z.files) > 4 else "")
            raise MapError(f"{p}: not a semslam map (no manifest; it holds {shown or 'nothing'}); {expected}")
        try:
            manifest = json.loads(bytes(z["manifest"]).decode())
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise MapError(f"{p}: the map's manifest does not read ({_short(e)}); the file is damaged") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            fmt = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
            raise MapError(f"{p}: not a semslam map (format {fmt!r}); {expected}")
        v = manifest.get("schema_version")
        if not isinstance(v, int) or v < 1:
            raise MapError(f"{p}: unknown map schema version {v!r}; this semslam reads version {SCHEMA_VERSION}")
        if v > SCHEMA_VERSION:
            raise MapError(f"{p}: map schema version {v} is newer than this semslam reads ({SCHEMA_VERSION}); update semslam")
        try:
            arrays = {k: z[k] for k in z.files if k != "manifest"}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise MapError(f"{p}: the map's arrays do not read ({_short(e)}); the file is damaged") from None
    missing = [k for k in ("kf.id", "feat.desc", "pt.xyz", "obs.point", "covis", "pg.ids", "bk.held") if k not in arrays]
    if missing:
        raise MapError(f"{p}: the map lacks {', '.join(missing)}; the file is damaged or not written by semslam")
    return SavedMap(p, manifest, arrays, (time.perf_counter() - t0) * 1000.0)


def map_info(saved: SavedMap) -> dict:
    """Figures for ``semslam maps info``: version, sizes, counts, maps, objects per class."""
    m, a = saved.manifest, saved.arrays
    size = saved.path.stat().st_size
    n_kf = max(int(m["counts"]["keyframes"]), 1)
    per_class: dict[str, int] = {}
    for o in m.get("objects", []):
        c = o.get("class", "?")
        per_class[c] = per_class.get(c, 0) + 1
    groups: dict[str, int] = {}
    for k, v in a.items():
        g = k.split(".")[0]
        groups[g] = groups.get(g, 0) + int(v.nbytes)
    return {"path": str(saved.path), "format": m["format"], "schema_version": m["schema_version"],
            "created": m.get("created"), "semslam_version": m.get("semslam_version"),
            "file_bytes": size, "bytes_per_keyframe": size / n_kf, "bytes_by_part": groups,
            "camera": m["camera"], "depth_source": m.get("depth_source"), "graph_mode": m.get("graph_mode"),
            "dataset": m.get("dataset"), "counts": m["counts"], "maps": m.get("maps"),
            "place_db": m.get("place_db"), "objects_by_class": per_class, "sessions": m.get("sessions", []),
            "load_ms": saved.load_ms}


# ----------------------------------------------------------------------------- restoring


def restore_map(saved: SavedMap, system, backend, semantic=None) -> None:
    """Fill a fresh system (no frame processed yet) with a saved map.

    The frontend gets the keyframes, map points with their observations and the covisibility graph;
    it has no pose until the first frame relocalises into the map (``slam.relocalization``). The
    back end gets the pose graph with its loop factors and the place database (the run's encoder
    must be of the map's kind); the semantic map its evidence and detections. Raises ``MapError``
    (one line) when the map does not fit the run: another camera, graph mode or place encoder.
    """
    m, a, p = saved.manifest, saved.arrays, saved.path
    fe = system.frontend
    if fe.keyframes:
        raise MapError(f"{p}: a map can only be loaded into a system that has not started")
    cam = m["camera"]
    here = system.camera
    if (int(cam["width"]), int(cam["height"])) != (here.width, here.height) or not np.allclose(cam["K"], here.K, rtol=1e-4, atol=1e-3):
        raise MapError(f"{p}: the map's camera (fx {cam['K'][0][0]:.1f}, {cam['width']}x{cam['height']}) is not this run's "
                       f"(fx {here.fx:.1f}, {here.width}x{here.height}); expected a map made with the same camera")
    if m.get("graph_mode") != backend.mode:
        raise MapError(f"{p}: the map's pose graph is {m.get('graph_mode')}, this run's {backend.mode}; "
                       f"use the map's depth source ({m.get('depth_source')}) or loops.graph_mode: {m.get('graph_mode')}")
    if m.get("depth_source") != system.cfg.depth.source:
        log.warning("%s: map made with %s depth, this run uses %s", p, m.get("depth_source"), system.cfg.depth.source)

    # Keyframes and their features.
    off = a["kf.offset"]
    kfs = []
    for i in range(len(a["kf.id"])):
        s = slice(int(off[i]), int(off[i + 1]))
        feats = Features(a["feat.uv"][s].copy(), a["feat.uv_raw"][s].copy(), a["feat.octave"][s].astype(np.int32),
                         a["feat.desc"][s].copy(), a["feat.depth_m"][s].copy(), a["feat.xyz_cam"][s].copy())
        parent = int(a["kf.parent"][i])
        kfs.append(Keyframe(int(a["kf.id"][i]), int(a["kf.frame_index"][i]), float(a["kf.timestamp_s"][i]),
                            a["kf.T_world_cam"][i].copy(), feats, a["feat.point_id"][s].copy(), bool(a["kf.culled"][i]),
                            None if parent < 0 else parent, a["kf.T_parent_kf"][i].copy() if parent >= 0 else None,
                            int(a["kf.map_id"][i])))
    if any(kf.id != j for j, kf in enumerate(kfs)):
        raise MapError(f"{p}: keyframe ids are not 0..{len(kfs) - 1} in order; the file is damaged")
    fe.keyframes[:] = kfs  # in place: local mapping and the semantic map hold the same list

    # Map points with their observations, covisibility.
    mp = fe.map
    for name in ("xyz", "desc", "normal", "weight", "ref_kf", "last_kf", "n_visible", "n_found", "alive", "color"):
        setattr(mp, name, a[f"pt.{name}"].copy())
    mp.obs = [{} for _ in range(len(mp.xyz))]
    for pt, k, kp in zip(a["obs.point"].tolist(), a["obs.kf"].tolist(), a["obs.kp"].tolist()):
        mp.obs[pt][k] = kp
    fe.mapper.covis.set_edges(a["covis"])
    fe.depth_scale = float(m.get("depth_scale", 1.0))
    # A monocular session on a loaded map relocalises into it instead of initialising a new one.
    fe._initializing = False

    # Pose graph, back end, place database.
    graph = {k[3:]: v for k, v in a.items() if k.startswith("pg.")}
    bk = {k[3:]: v for k, v in a.items() if k.startswith("bk.")}
    backend.load_state({**bk, "graph": graph})
    places = backend.loop_closer.encoder
    meta = m.get("place_db")
    if meta and meta["storage"] != "none" and places is not None:
        if not hasattr(places, "restore") or places.kind != meta["encoder"]:
            raise MapError(f"{p}: the map's place database holds {meta['encoder']} vectors, this run's encoder is "
                           f"{getattr(places, 'kind', type(places).__name__)}; run with the map's loops.encoder")
        ids = a["place.ids"]
        if meta["storage"] == "sparse":
            o, dim = a["place.offset"], int(a["place.dim"])
            descs = []
            for i in range(len(ids)):
                v = np.zeros(dim, np.float32)
                v[a["place.index"][o[i]:o[i + 1]]] = a["place.value"][o[i]:o[i + 1]]
                descs.append(v)
        else:
            descs = list(a["place.dense"])
        try:
            places.restore(ids, descs)
        except ValueError as e:
            raise MapError(f"{p}: the map's place vectors do not fit this run's encoder ({e})") from None

    if semantic is not None and m.get("semantic"):
        sem = {k[4:]: v for k, v in a.items() if k.startswith("sem.")}
        ev = np.zeros(tuple(sem.pop("evidence_shape").tolist()), np.float32)
        ev[sem.pop("evidence_point"), sem.pop("evidence_class")] = sem.pop("evidence_value")
        sem["evidence"] = ev
        try:
            semantic.load_state(sem, m["semantic"])
        except ValueError as e:
            raise MapError(f"{p}: {e}; run with the map's detector") from None
    log.info("map %s: %d keyframes, %d points restored (read in %.0f ms)", p, len(kfs), mp.n_alive, saved.load_ms)


def _short(e: BaseException) -> str:
    return " ".join(str(e).split())[:120] or type(e).__name__


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("semslam")
    except Exception:  # noqa: BLE001 (not installed: a source tree)
        return "unknown"
