"""matplotlib figures of results: the trajectory against ground truth, and its errors.

- ``trajectory.png``: top view (looking down the cameras' mean image-down axis), ground
  truth dashed, the aligned estimate coloured by its position error (APE), start and end marked,
  accepted loops drawn as segments between the two keyframes they join.
- ``errors.png``: APE over time with its RMSE and median, and the histogram of the RPE over one frame.

``plot_run(run_dir)`` draws both from a results folder (``poses_tum.txt``, ``gt_tum.txt``,
``keyframes.csv``, ``loops.csv``); ``plot_pair`` from any two trajectory files. matplotlib is
imported inside the functions with the Agg backend (no display needed).
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np

from slam.trajectory_files import TrajectoryFormat, aligned_pair

log = logging.getLogger(__name__)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def top_view_axes(ref_poses: np.ndarray) -> tuple[int, int]:
    """The two world axes (indices, ascending) of the top view of ref_poses (N, 4, 4) T_world_cam.

    "Up" is the world axis closest to the cameras' mean image-down direction (camera y): world y for
    KITTI (camera frame of the first image), z for TUM's motion-capture frame and the synthetic
    room. When the cameras roll too much for that to be clear, the axis the path spreads least along.
    """
    down = ref_poses[:, :3, 1].mean(axis=0)
    if np.linalg.norm(down) > 0.5:
        up = int(np.argmax(np.abs(down)))
    else:
        up = int(np.argmin(np.ptp(ref_poses[:, :3, 3], axis=0)))
    a, b = (k for k in range(3) if k != up)
    return a, b


def accepted_loops(run_dir: Path) -> list[tuple[float, float]]:
    """(query timestamp_s, match timestamp_s) of every accepted loop of a results folder (empty if none)."""
    loops, kfs = run_dir / "loops.csv", run_dir / "keyframes.csv"
    if not loops.is_file() or not kfs.is_file():
        return []
    with open(kfs, newline="") as f:
        stamp = {int(r["kf_id"]): float(r["timestamp_s"]) for r in csv.DictReader(f)}
    out = []
    with open(loops, newline="") as f:
        for r in csv.DictReader(f):
            if r.get("status") == "accepted":
                q, m = int(r["query_kf"]), int(r["match_kf"])
                if q in stamp and m in stamp:
                    out.append((stamp[q], stamp[m]))
    return out


def plot_trajectory(pair: dict, out: Path, loops: list[tuple[float, float]] = (), title: str = "") -> Path:
    """Top view of ``pair`` (``slam.trajectory_files.aligned_pair``): GT dashed, estimate coloured by APE, loops.

    loops: (timestamp_s, timestamp_s) of keyframe pairs joined by a loop, in the estimate's stamps.
    """
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    est, ref, ape = pair["est"][:, :3, 3], pair["ref"][:, :3, 3], pair["ape_m"]
    a, b = top_view_axes(pair["ref"])
    names = "xyz"
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(ref[:, a], ref[:, b], "--", color="0.35", lw=1.2, label="ground truth")
    seg = np.stack([est[:-1][:, [a, b]], est[1:][:, [a, b]]], axis=1)
    lc = LineCollection(seg, cmap="plasma", linewidths=2.2)
    lc.set_array(0.5 * (ape[:-1] + ape[1:]))
    ax.add_collection(lc)
    cb = fig.colorbar(lc, ax=ax, fraction=0.046, pad=0.03)
    cb.set_label("position error after alignment (m)")
    ax.plot(*est[0, [a, b]], "o", color="green", ms=7, label="start")
    ax.plot(*est[-1, [a, b]], "s", color="black", ms=6, label="end")
    t = pair["t"]
    for n, (tq, tm) in enumerate(loops):
        iq, im = (int(np.argmin(np.abs(t - s))) for s in (tq, tm))
        ax.plot(est[[iq, im], a], est[[iq, im], b], "-", color="tab:cyan", lw=2.5, alpha=0.9,
                label="loop closed" if n == 0 else None)
        ax.plot(est[[iq, im], a], est[[iq, im], b], "o", color="tab:cyan", ms=5)
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.grid(alpha=0.3)
    rmse = float(np.sqrt(np.mean(ape**2)))
    scale = f", scale {pair['scale']:.3f}" if pair["align"] == "sim3" else ""
    ax.set_title(f"{title}\nATE {pair['align'].upper()} RMSE {rmse:.3f} m over {len(ape)} poses{scale}".strip(), fontsize=10)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_errors(pair: dict, out: Path, title: str = "") -> Path:
    """APE over time (with RMSE and median) and the histogram of the one-frame RPE (translation)."""
    plt = _pyplot()
    t = pair["t"] - pair["t"][0]
    ape, rpe = pair["ape_m"], pair["rpe_trans_m"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4))
    ax0.plot(t, ape, color="tab:red", lw=1.2, label="APE")
    rmse = float(np.sqrt(np.mean(ape**2)))
    ax0.axhline(rmse, color="black", lw=1, ls="--", label=f"RMSE {rmse:.4f} m")
    ax0.axhline(float(np.median(ape)), color="0.5", lw=1, ls=":", label=f"median {np.median(ape):.4f} m")
    ax0.set_xlabel("frame" if pair.get("t_unit") == "frame" else "time (s)")
    ax0.set_ylabel(f"position error, {pair['align'].upper()} aligned (m)")
    ax0.set_ylim(bottom=0)
    ax0.grid(alpha=0.3)
    ax0.legend(fontsize=8)
    ax0.set_title("absolute trajectory error over time", fontsize=10)
    ax1.hist(rpe * 1000.0, bins=min(40, max(5, len(rpe) // 4)), color="tab:blue", alpha=0.8)
    rpe_rmse = float(np.sqrt(np.mean(rpe**2)))
    ax1.axvline(rpe_rmse * 1000.0, color="black", ls="--", lw=1, label=f"RMSE {rpe_rmse * 1000:.2f} mm")
    ax1.set_xlabel("relative translation error over one frame (mm)")
    ax1.set_ylabel("frame pairs")
    ax1.set_yscale("log" if len(rpe) > 500 else "linear")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    ax1.set_title(f"RPE histogram ({len(rpe)} pairs)", fontsize=10)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_pair(est: Path, ref: Path, out_dir: Path, est_format: TrajectoryFormat = "auto",
              ref_format: TrajectoryFormat = "auto", align_mode: str = "se3", max_dt_s: float = 0.01,
              loops: list[tuple[float, float]] = (), title: str = "") -> list[Path]:
    """``trajectory.png`` and ``errors.png`` of estimate file ``est`` against ``ref`` in ``out_dir``."""
    pair = aligned_pair(est, ref, est_format, ref_format, align_mode, max_dt_s)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    title = title or f"{Path(est).name} vs {Path(ref).name}"
    return [plot_trajectory(pair, out_dir / "trajectory.png", loops, title), plot_errors(pair, out_dir / "errors.png", title)]


def plot_run(run_dir: Path, align_mode: str = "se3") -> list[Path]:
    """Both figures of a results folder with ground truth (``gt_tum.txt``); [] without it."""
    run_dir = Path(run_dir)
    est, gt = run_dir / "poses_tum.txt", run_dir / "gt_tum.txt"
    if not est.is_file() or not gt.is_file():
        return []
    real = run_dir.resolve()
    title = f"{real.parent.name}/{real.name}"
    return plot_pair(est, gt, run_dir, "tum", "tum", align_mode, loops=accepted_loops(run_dir), title=title)


def plot_batch(rows: list[dict], out: Path) -> Path:
    """The comparison figure of a batch (``app.batch``): one panel per sequence, one bar group per
    configuration with the ATE RMSE after SE(3) and Sim(3) alignment (mean over the finished
    repeats, whiskers from min to max), the mean fps written above, runs that did not finish counted
    under the configuration's name.

    rows: ``app.batch.collect_rows`` (keys ``sequence``, ``config``, ``status``, ``ate_se3_m``,
    ``ate_sim3_m``, ``fps``). The figure is written atomically to ``out`` (PNG).
    """
    import os

    plt = _pyplot()
    sequences = sorted({r["sequence"] or "?" for r in rows})
    fig, axes = plt.subplots(1, len(sequences), figsize=(max(4.0, 3.2 * len(sequences)), 4.2), squeeze=False)
    for ax, seq in zip(axes[0], sequences):
        mine = [r for r in rows if (r["sequence"] or "?") == seq]
        configs = sorted({r["config"] or "?" for r in mine})
        for x, cfg in enumerate(configs):
            runs = [r for r in mine if (r["config"] or "?") == cfg]
            ok = [r for r in runs if r["status"] == "finished" and r["ate_se3_m"] is not None]
            for dx, key, color in ((-0.18, "ate_se3_m", "tab:blue"), (0.18, "ate_sim3_m", "tab:orange")):
                vals = np.array([r[key] for r in ok if r[key] is not None], float)
                if len(vals):
                    m = float(vals.mean())
                    ax.bar(x + dx, m, width=0.34, color=color, yerr=[[m - vals.min()], [vals.max() - m]], capsize=3)
            fps = [r["fps"] for r in ok if r["fps"] is not None]
            top = max([r["ate_se3_m"] for r in ok] + [r["ate_sim3_m"] or 0 for r in ok] + [0.0])
            if fps:
                ax.text(x, top * 1.04, f"{np.mean(fps):.1f} fps", ha="center", va="bottom", fontsize=7)
            bad = len(runs) - len(ok)
            configs[x] = f"{cfg}\n{len(ok)} ok" + (f", {bad} not finished" if bad else "")
        ax.set_xticks(range(len(configs)), configs, fontsize=7, rotation=20)
        ax.set_title(seq, fontsize=9)
        ax.set_ylabel("ATE RMSE (m)")
        ax.grid(axis="y", alpha=0.3)
        ax.set_ylim(bottom=0, top=ax.get_ylim()[1] * 1.12)
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(color="tab:blue", label="ATE SE(3)"), Patch(color="tab:orange", label="ATE Sim(3)")],
               fontsize=7, loc="upper right")
    fig.suptitle("batch: configurations per sequence (mean over repeats, min-max whiskers)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.92, 1))
    out = Path(out)
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out)
    return out
