"""Loop-detection evaluation: PR curve, AP and max recall at 100 % precision of MetricNet variants.

A dataset is a folder with images and a loop ground-truth matrix, in the layout of RTAB-Map's
samples (``samples/1.jpg .. N.jpg``, ``samples_GT.bmp`` N x N, pixel (row i, col j) white = image
i+1 closes a loop with earlier image j+1). Every pair (i, j) with ``i - j > min_gap`` is a
candidate (loop search skips recent frames); its score is what the place database returns when
image i queries a database holding every image. The PR curve sweeps the score threshold over the
candidates; AP is the area under it (step-wise, precision at each new recall); max recall at 100 %
precision is the recall of the last threshold before the first false positive.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from nets.metricnet import MetricNet, load_metricnet
from nets.place_db import MetricNetPlaceEncoder, fit_pca_basis
from slam.datasets.base import read_image_rgb
from slam.errors import DatasetError

logger = logging.getLogger(__name__)

ALL_VARIANTS = ("metricnet", "metricnet_3x3", "omega", "alpha", "pairwise", "cosine", "euclidean", "ave_simi")
BOW_VARIANT = "orb_bow"
"""The classical peer (``slam.bow``: ORB bag of words, TF-IDF, DBoW2 L1 score) in the same harness."""
GEM_VARIANT = "gem"
"""The SLAM run's default loop proposer (``nets.place_gem``: ImageNet MobileNetV2, GeM pooling, cosine)."""


# ----------------------------------------------------------------------------------------------
# Metrics


def pr_curve(scores: np.ndarray, labels: np.ndarray) -> dict[str, np.ndarray]:
    """Precision and recall at every distinct score threshold (``score >= t`` is a detection).

    scores: (K,) float; labels: (K,) bool, at least one positive. Returns ``threshold`` (T,)
    descending, ``precision`` (T,) and ``recall`` (T,); tied scores form one threshold.
    """
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.asarray(labels, dtype=bool)
    n_pos = int(labels.sum())
    if n_pos == 0:
        raise ValueError("a PR curve needs at least one positive")
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    tp = np.cumsum(y)
    fp = np.cumsum(~y)
    last = np.r_[np.nonzero(np.diff(s))[0], len(s) - 1]  # last index of each tie group
    return {"threshold": s[last], "precision": tp[last] / (tp[last] + fp[last]), "recall": tp[last] / n_pos}


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the PR curve: ``sum_k (R_k - R_{k-1}) P_k`` over the thresholds (R_0 = 0)."""
    c = pr_curve(scores, labels)
    return float(np.sum(np.diff(np.r_[0.0, c["recall"]]) * c["precision"]))


def max_recall_at_full_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """The largest recall among thresholds whose precision is exactly 1 (0 if none)."""
    c = pr_curve(scores, labels)
    ok = c["precision"] >= 1.0
    return float(c["recall"][ok].max()) if ok.any() else 0.0


def candidate_mask(n: int, min_gap: int) -> np.ndarray:
    """(n, n) bool: True where query i is later than match j by more than ``min_gap`` frames."""
    i, j = np.indices((n, n))
    return (i - j) > min_gap


# ----------------------------------------------------------------------------------------------
# Data


def load_loop_dataset(dataset_dir: str | Path) -> tuple[list[np.ndarray], np.ndarray]:
    """Images and loop ground truth of an RTAB-Map-style folder.

    Returns rgbs: N images (H, W, 3) uint8 RGB in index order, and gt: (N, N) bool with
    gt[i, j] True when image i closes a loop with earlier image j.
    """
    root = Path(dataset_dir)
    gt_path = root / "samples_GT.bmp"
    if not gt_path.is_file():
        raise DatasetError(f"{root}: no samples_GT.bmp loop ground-truth matrix")
    import cv2

    gt_img = cv2.imread(str(gt_path), cv2.IMREAD_GRAYSCALE)
    if gt_img is None or gt_img.shape[0] != gt_img.shape[1]:
        raise DatasetError(f"{gt_path}: expected a square image")
    n = gt_img.shape[0]
    paths = [root / "samples" / f"{k}.jpg" for k in range(1, n + 1)]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise DatasetError(f"{root}: {len(missing)} of {n} images missing, e.g. {missing[0]}")
    return [read_image_rgb(p) for p in paths], gt_img > 127


# ----------------------------------------------------------------------------------------------
# Scoring every candidate pair through the place database


def score_all_pairs(encoder: MetricNetPlaceEncoder, F: torch.Tensor) -> np.ndarray:
    """(N, N) float32 scores: row i = image i querying a database that holds all N images.

    F: (N, C, h, w) trunk maps of the N images. The encoder's database is reset.
    """
    desc = encoder.descriptors_from_features(F)
    encoder.db = type(encoder.db)(encoder.db.variant, encoder.db.dtype.name)
    encoder.db.add_many(np.arange(len(desc)), desc)
    return np.stack([encoder.query(d)[1] for d in desc])


def _trunk_maps(model: MetricNet, rgbs: Sequence[np.ndarray], batch: int = 16) -> torch.Tensor:
    enc = MetricNetPlaceEncoder(model)
    return torch.cat([enc.features(rgbs[s : s + batch]) for s in range(0, len(rgbs), batch)])


def eval_loops(
    dataset_dir: str | Path,
    variants: Sequence[str] = ALL_VARIANTS,
    backbone: str = "mobilenet_v2",
    layer: str | None = None,
    out_dir: str | Path | None = None,
    min_gap: int = 10,
    *,
    weights: str | None = None,
    checkpoint: str | Path | None = None,
    fp16: bool = False,
    pca_dim: int | None = None,
    pca_fit_rgbs: Sequence[np.ndarray] | None = None,
    bow_vocabulary: str | Path | None = None,
) -> dict:
    """Evaluate MetricNet variants on a loop dataset; optionally write CSV, PNG and JSON to out_dir.

    Args:
        dataset_dir: RTAB-Map-style folder (see ``load_loop_dataset``).
        variants: names from ``nets.metricnet.VARIANTS``, patch ones optionally ``_GxG``.
        backbone, layer, weights: the trunk (see ``MetricNet``); ignored when checkpoint is given.
        checkpoint: a trained MetricNet checkpoint (its trunk is used for every variant).
        min_gap: candidates are pairs with ``i - j > min_gap``.
        fp16: float16 database storage.
        pca_dim, pca_fit_rgbs: project every descriptor on a ``pca_dim`` basis fitted, per variant,
            on the descriptors of these other images (H, W, 3) uint8 (at most their count x P dims).
        bow_vocabulary: .npz vocabulary for the ``orb_bow`` variant (None = ``slam.bow``'s default,
            trained on other images of ../shared and cached in ~/.cache/semslam).

    Returns {"trunk": label, "n_candidates", "n_positives", "variants": {name: {"ap",
    "max_recall_at_p100", "pr": {threshold, precision, recall} lists}}, "seconds"}.
    """
    t0 = time.perf_counter()
    rgbs, gt = load_loop_dataset(dataset_dir)
    mask = candidate_mask(len(rgbs), min_gap)
    labels = gt[mask]
    if gt[~mask].any():
        logger.warning("%d ground-truth loops are closer than min_gap=%d and are not counted", int(gt[~mask].sum()), min_gap)

    results: dict[str, dict] = {}
    bow_info = None
    if BOW_VARIANT in variants:
        scores, bow_info = _bow_scores(rgbs, bow_vocabulary)
        results[BOW_VARIANT] = _variant_result(scores[mask], labels)
        logger.info("%s: AP %.4f, max recall@100%%P %.4f", BOW_VARIANT, results[BOW_VARIANT]["ap"], results[BOW_VARIANT]["max_recall_at_p100"])
        variants = [v for v in variants if v != BOW_VARIANT]
    if GEM_VARIANT in variants:
        results[GEM_VARIANT] = _variant_result(_gem_scores(rgbs)[mask], labels)
        logger.info("%s: AP %.4f, max recall@100%%P %.4f", GEM_VARIANT, results[GEM_VARIANT]["ap"], results[GEM_VARIANT]["max_recall_at_p100"])
        variants = [v for v in variants if v != GEM_VARIANT]

    torch.manual_seed(0)  # a random-init trunk is the same one on every call
    if checkpoint is not None:
        trunk_model = load_metricnet(checkpoint)
    else:
        trunk_model = MetricNet(backbone, layer, 2, "metricnet", weights)
    F = _trunk_maps(trunk_model, rgbs)
    origin = "trained" if checkpoint else ("imagenet" if trunk_model.pretrained else "RANDOM init")
    trunk = f"{trunk_model.backbone}/{trunk_model.layer} ({origin})"

    F_pca = None if pca_dim is None or pca_fit_rgbs is None else _trunk_maps(trunk_model, pca_fit_rgbs)
    for name in variants:
        trunk_model.set_variant(name)
        enc = MetricNetPlaceEncoder(trunk_model, fp16=fp16)
        if F_pca is not None:
            # Fitted per variant: patch and whole-map descriptors live in different spaces.
            fit = enc.descriptors_from_features(F_pca)
            fit = fit.reshape(-1, fit.shape[-1])
            enc.pca_basis = torch.from_numpy(fit_pca_basis(fit, min(pca_dim, *fit.shape)))
        results[name] = _variant_result(score_all_pairs(enc, F)[mask], labels)
        logger.info("%s %s: AP %.4f, max recall@100%%P %.4f", trunk, name, results[name]["ap"], results[name]["max_recall_at_p100"])

    report = {
        "dataset": str(dataset_dir),
        "trunk": trunk,
        "min_gap": min_gap,
        "n_candidates": int(mask.sum()),
        "n_positives": int(labels.sum()),
        "fp16": fp16,
        "pca_dim": None if F_pca is None else pca_dim,
        "variants": results,
        "bow": bow_info,
        "seconds": time.perf_counter() - t0,
    }
    if out_dir is not None:
        write_report(report, Path(out_dir))
    return report


def _variant_result(scores: np.ndarray, labels: np.ndarray) -> dict:
    curve = pr_curve(scores, labels)
    return {
        "ap": average_precision(scores, labels),
        "max_recall_at_p100": max_recall_at_full_precision(scores, labels),
        "pr": {k: v.tolist() for k, v in curve.items()},
    }


def _gem_scores(rgbs: Sequence[np.ndarray]) -> np.ndarray:
    """(N, N) cosine scores of the GeM place encoder's unit descriptors."""
    from nets.place_gem import GemPlaceEncoder

    enc = GemPlaceEncoder()
    D = np.stack([enc.encode(rgb) for rgb in rgbs]).astype(np.float64)
    return D @ D.T


def _bow_scores(rgbs: Sequence[np.ndarray], vocabulary: str | Path | None) -> tuple[np.ndarray, dict]:
    """(N, N) DBoW2 L1 scores through ``OrbBowPlaceEncoder``'s database, and the vocabulary's description."""
    from slam.bow import OrbBowPlaceEncoder, OrbVocabulary, bow_score_matrix, default_vocabulary

    voc = OrbVocabulary.load(vocabulary) if vocabulary else default_vocabulary()
    enc = OrbBowPlaceEncoder(voc)
    S = bow_score_matrix([enc.encode(rgb) for rgb in rgbs])
    info = {"n_words": voc.n_words, "k": voc.k, "levels": voc.levels, "train_images": voc.n_train_images,
            "train_descriptors": voc.n_train_descriptors, "vocabulary": str(vocabulary or "default")}
    return S, info


def write_report(report: dict, out_dir: Path) -> None:
    """``loops_metrics.json`` (no curves), ``loops_pr.csv`` (variant, threshold, precision, recall), ``loops_pr.png``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {k: v for k, v in report.items() if k != "variants"}
    summary["variants"] = {n: {"ap": r["ap"], "max_recall_at_p100": r["max_recall_at_p100"]} for n, r in report["variants"].items()}
    (out_dir / "loops_metrics.json").write_text(json.dumps(summary, indent=2))
    with open(out_dir / "loops_pr.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant", "threshold", "precision", "recall"])
        for name, r in report["variants"].items():
            for t, p, rc in zip(r["pr"]["threshold"], r["pr"]["precision"], r["pr"]["recall"]):
                w.writerow([name, f"{t:.6g}", f"{p:.6f}", f"{rc:.6f}"])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    for name, r in report["variants"].items():
        ax.plot(r["pr"]["recall"], r["pr"]["precision"], label=f"{name} (AP {r['ap']:.3f}, R@100%P {r['max_recall_at_p100']:.3f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{Path(report['dataset']).name}: {report['trunk']}, i - j > {report['min_gap']}", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "loops_pr.png", dpi=120)
    plt.close(fig)
