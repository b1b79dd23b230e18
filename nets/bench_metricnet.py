"""Speed of MetricNet on this CPU: trunk ms per image, matrix and score ms per pair, database query
ms against N stored keyframes (up to 50k: memory of the database reported), parameters and FLOPs
(the seed's Table 6 and Figure 16), and the ORB bag-of-words peer's inverted-file query at the same N.

The seed reports 2.47 M parameters and 1.03 GFLOPs for AlexNet's conv layers at 240x320: that is
the multiply-accumulate count (our count: 1.02 G MACs = 2.05 GFLOPs as ``FlopCounterMode`` counts,
2 FLOPs per MAC). Timing numbers depend on the machine's load; medians of repeated runs.
"""

from __future__ import annotations

import logging
import re
import time
from typing import Callable, Sequence

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from nets.metricnet import INPUT_HW, MetricNet, cosine_matrix, count_params, matrix_score
from nets.place_db import PlaceDatabase

logger = logging.getLogger(__name__)

SEED_PARAMS_M = 2.47
SEED_GFLOPS = 1.03


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def _random_database(n: int, P: int, D: int, dtype: str, variant: str, seed: int, chunk: int = 500) -> PlaceDatabase:
    """A database of n random non-negative sparse-ish descriptors (P, D), added in chunks."""
    g = torch.Generator().manual_seed(seed)
    db = PlaceDatabase(variant, dtype)
    for s in range(0, n, chunk):
        b = min(chunk, n - s)
        x = torch.rand(b, P, D, generator=g).sub_(0.5).clamp_(min=0)
        db.add_many(np.arange(s, s + b), x.numpy())
    return db


def bench_metricnet(
    backbones: Sequence[str] = ("alexnet", "mobilenet_v2"),
    db_sizes: Sequence[int] = (1000, 10000, 50000),
    threads: Sequence[int] = (1, 2),
    storages: Sequence[str] = ("float32", "float16", "pca256", "pca256+float16", "pca128+float16"),
    repeats: int = 10,
    seed: int = 0,
    bow: bool = True,
    max_db_bytes: float = 8e9,
) -> dict:
    """Benchmark every backbone (default layer, 2x2 grid, weights irrelevant: random init).

    storages: database forms: "float32", "float16", "pca<k>" (k dims per patch) or "pca<k>+float16".
    max_db_bytes: a (storage, N) whose database would need more memory than this is skipped (its row
    says "skipped"); MobileNetV2 float32 at 50k uses 5.1 GB, AlexNet float32 at 50k 12.9 GB.
    Returns {backbone: {"layer", "feature_shape", "params", "params_M", "flops_G", "macs_G",
    "seed": {"params_M", "gflops"}, "extract_ms": {threads: ms per 240x320 image},
    "matrix_ms_per_pair", "score_ms_per_pair", "query": [{"storage", "n", "ms", "ms_per_1k",
    "bytes_per_keyframe", "db_MB"}]}} plus "torch_threads_default" and, with bow, "orb_bow"
    (``bench_bow_query``).
    """
    default_threads = torch.get_num_threads()
    out: dict = {"torch_threads_default": default_threads, "input_hw": INPUT_HW}
    try:
        for backbone in backbones:
            torch.manual_seed(seed)
            net = MetricNet(backbone, weights="random").eval()
            x = torch.rand(1, 3, *INPUT_HW)
            with torch.no_grad():
                F = net.extract(x)
                with FlopCounterMode(display=False) as fc:
                    net.trunk(x)
                flops = fc.get_total_flops()
                res: dict = {
                    "layer": net.layer,
                    "feature_shape": list(F.shape[1:]),
                    "params": count_params(net),
                    "params_M": count_params(net) / 1e6,
                    "flops_G": flops / 1e9,
                    "macs_G": flops / 2e9,
                    "seed": {"params_M": SEED_PARAMS_M, "gflops": SEED_GFLOPS},
                    "extract_ms": {},
                }
                for t in threads:
                    torch.set_num_threads(t)
                    res["extract_ms"][t] = _median_ms(lambda: net.describe(x), repeats)
                torch.set_num_threads(1)

                d = net.describe(torch.rand(2, 3, *INPUT_HW))
                d0, d1 = d[:1], d[1:]
                M = cosine_matrix(d0, d1)
                res["patch_dim"] = int(d.shape[-1])
                res["matrix_ms_per_pair"] = _median_ms(lambda: cosine_matrix(d0, d1), 20 * repeats)
                res["score_ms_per_pair"] = _median_ms(lambda: matrix_score(M), 20 * repeats)

                res["query"] = []
                P, D = d.shape[1:]
                for storage in storages:
                    dtype = "float16" if "float16" in storage else "float32"
                    pca = re.match(r"pca(\d+)", storage)
                    dim = int(pca.group(1)) if pca else D
                    for n in db_sizes:
                        need = n * (P * dim * (2 if dtype == "float16" else 4) + P * 4 + 8)
                        if need > max_db_bytes:
                            res["query"].append({"storage": storage, "n": n, "skipped": f"needs {need / 1e9:.1f} GB"})
                            continue
                        db = _random_database(n, P, dim, dtype, "metricnet", seed)
                        q = np.random.default_rng(seed).random((P, dim)).astype(np.float32)
                        ms = _median_ms(lambda: db.query(q), max(3, repeats // 2), warmup=1)
                        res["query"].append(
                            {"storage": storage, "n": n, "ms": ms, "ms_per_1k": ms / n * 1000,
                             "bytes_per_keyframe": db.nbytes_per_keyframe, "db_MB": _db_megabytes(db)}
                        )
                        logger.info("%s %s N=%d: %.2f ms", backbone, storage, n, ms)
                        del db
            out[backbone] = res
        if bow:
            out["orb_bow"] = bench_bow_query(db_sizes, repeats=max(3, repeats // 2), seed=seed)
    finally:
        torch.set_num_threads(default_threads)
    return out


def _db_megabytes(db: PlaceDatabase) -> float:
    """Memory held by a database's arrays (allocated capacity, not only the used rows), MB."""
    arrays = [a for a in (db._units, db._norms, db._ids) if a is not None]
    return sum(a.nbytes for a in arrays) / 1e6


def bench_bow_query(
    db_sizes: Sequence[int] = (1000, 10000, 50000),
    n_words: int = 10000,
    words_per_keyframe: int = 600,
    repeats: int = 5,
    seed: int = 0,
) -> dict:
    """Query ms of ``slam.bow.BowDatabase`` (inverted file, L1 score) against N keyframes.

    Keyframes are random BoW vectors with ``words_per_keyframe`` distinct words drawn uniformly from
    ``n_words`` (the default vocabulary has 9982 words; an RTAB-Map image with 1000 ORB features
    has about 600 distinct words). Uniform words make every posting list about N x 600 / 10^4 long;
    real words are skewed (stop words), which DBoW2 handles by its idf (common words weigh ~0).
    Returns {"n_words", "words_per_keyframe", "query": [{"n", "ms", "ms_per_1k", "bytes_per_keyframe", "db_MB"}]}.
    """
    from slam.bow import BowDatabase

    rng = np.random.default_rng(seed)

    def vecs(b: int) -> np.ndarray:
        V = np.zeros((b, n_words), np.float32)
        for row in V:
            row[rng.choice(n_words, words_per_keyframe, replace=False)] = rng.random(words_per_keyframe, dtype=np.float32)
        return V

    res: dict = {"n_words": n_words, "words_per_keyframe": words_per_keyframe, "query": []}
    db = BowDatabase(n_words)
    for n in sorted(db_sizes):
        while len(db) < n:
            m = min(1000, n - len(db))
            db.add_many(np.arange(len(db), len(db) + m), vecs(m))
        q = vecs(1)[0]
        ms = _median_ms(lambda: db.query(q), repeats, warmup=1)
        capacity = sum(r.nbytes + v.nbytes for r, v in zip(db._post_rows, db._post_vals))
        res["query"].append({"n": n, "ms": ms, "ms_per_1k": ms / n * 1000, "bytes_per_keyframe": db.nbytes / n,
                             "db_MB": capacity / 1e6})
        logger.info("orb_bow N=%d: %.2f ms", n, ms)
    return res


def format_bench(report: dict) -> str:
    """A plain-text table of ``bench_metricnet``'s report."""
    lines = []
    for backbone, r in report.items():
        if not isinstance(r, dict) or "layer" not in r:
            continue
        ext = ", ".join(f"{t} thread(s) {ms:.1f} ms" for t, ms in r["extract_ms"].items())
        lines.append(
            f"{backbone}/{r['layer']} {tuple(r['feature_shape'])}: {r['params_M']:.3f} M params, {r['macs_G']:.3f} G MACs "
            f"({r['flops_G']:.3f} GFLOPs; seed AlexNet {r['seed']['params_M']} M, {r['seed']['gflops']} G)"
        )
        lines.append(f"  trunk+CWM per {report['input_hw'][0]}x{report['input_hw'][1]} image: {ext}")
        lines.append(f"  per pair (1 thread, D = {r['patch_dim']}): matrix {r['matrix_ms_per_pair']:.3f} ms, score {r['score_ms_per_pair']:.3f} ms")
        for q in r["query"]:
            if "skipped" in q:
                lines.append(f"  query {q['storage']:>8s} N={q['n']:>6d}: skipped ({q['skipped']})")
                continue
            lines.append(f"  query {q['storage']:>8s} N={q['n']:>6d}: {q['ms']:9.2f} ms ({q['ms_per_1k']:.2f} ms/1k, "
                         f"{q['bytes_per_keyframe']} B/keyframe, {q.get('db_MB', float('nan')):.1f} MB)")
    b = report.get("orb_bow")
    if b:
        lines.append(f"orb_bow inverted file ({b['n_words']} words, {b['words_per_keyframe']} per keyframe, uniform):")
        for q in b["query"]:
            lines.append(f"  query N={q['n']:>6d}: {q['ms']:9.2f} ms ({q['ms_per_1k']:.2f} ms/1k, {q['bytes_per_keyframe']:.0f} B/keyframe, {q['db_MB']:.1f} MB)")
    return "\n".join(lines)
