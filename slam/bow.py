"""ORB bag of words in the DBoW2 manner: the classical place recogniser of ORB-SLAM, as a peer of MetricNet.

* **Vocabulary**: a tree of binary words built by hierarchical k-majority clustering (k-means for
  binary strings: Hamming distance, each centre is the bitwise majority of its members; DBoW2's
  ``TemplatedVocabulary::create``) with branching ``k`` and depth ``L`` (at most k^L leaf words),
  seeded k-means++-style. It is learnt on images that are not the ones it is evaluated on.
* **Weights**: TF-IDF. idf_w = log(N / n_w), N training images, n_w of them containing word w;
  tf_w = (features of the image quantised to w) / (features of the image).
* **Score**: DBoW2's L1 score of the L1-normalised vectors,
  s(v1, v2) = 1 - 0.5 |v1/|v1|_1 - v2/|v2|_1|_1 in [0, 1]; for non-negative vectors this equals
  sum_w min(a_w, b_w) (a, b the normalised vectors), which only needs the words they share.
* **Database** (``OrbBowPlaceEncoder``): an inverted file (per word, the keyframes containing it and
  their weights); a query gathers the postings of its words in one vectorised pass and sums
  min(a_w, b_w) per keyframe with one ``bincount``: no Python loop over keyframes.

numpy + OpenCV only (``slam`` imports no torch).
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from slam.paths import project_weights_dir, shared_dir

log = logging.getLogger(__name__)

DEFAULT_K = 10
DEFAULT_LEVELS = 4
DEFAULT_FEATURES = 1000


# ----------------------------------------------------------------------------------------------
# ORB and binary helpers


def orb_descriptors(rgb: np.ndarray, n_features: int = DEFAULT_FEATURES) -> np.ndarray:
    """ORB descriptors (M, 32) uint8 of an image (H, W, 3) uint8 RGB or (H, W) gray (M may be 0)."""
    gray = rgb if rgb.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    orb = cv2.ORB_create(nfeatures=n_features)
    _, desc = orb.detectAndCompute(gray, None)
    return np.zeros((0, 32), np.uint8) if desc is None else desc


def _bits(desc: np.ndarray) -> np.ndarray:
    """(M, B) uint8 -> (M, 8B) float32 bits."""
    return np.unpackbits(np.asarray(desc, np.uint8), axis=1).astype(np.float32)


def _hamming_bits(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances (M, K) between bit rows a (M, n) and b (K, n), both 0/1 float32 (one product)."""
    return a.sum(1, keepdims=True) + b.sum(1)[None, :] - 2.0 * (a @ b.T)


def _k_majority(bits: np.ndarray, k: int, rng: np.random.Generator, iters: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Cluster bit rows (M, n) into at most k clusters: returns centres (k', n) 0/1 float32 and labels (M,)."""
    m = len(bits)
    if m <= k:
        return bits.copy(), np.arange(m)
    # k-means++ seeding on Hamming distance (as DBoW2).
    centres = [bits[rng.integers(m)]]
    d2 = _hamming_bits(bits, centres[0][None])[:, 0] ** 2
    for _ in range(1, k):
        total = d2.sum()
        if total <= 0:
            break
        c = bits[rng.choice(m, p=d2 / total)]
        centres.append(c)
        d2 = np.minimum(d2, _hamming_bits(bits, c[None])[:, 0] ** 2)
    C = np.stack(centres)
    labels = np.full(m, -1)
    for _ in range(iters):
        new = np.argmin(_hamming_bits(bits, C), axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        for j in range(len(C)):
            members = bits[labels == j]
            if len(members):
                C[j] = (members.mean(0) >= 0.5).astype(np.float32)
    keep = np.unique(labels)
    remap = np.full(len(C), -1)
    remap[keep] = np.arange(len(keep))
    return C[keep], remap[labels]


# ----------------------------------------------------------------------------------------------
# Vocabulary


class OrbVocabulary:
    """A vocabulary tree of binary words with idf weights.

    Arrays (all saved by ``save``): ``centres`` (n_nodes, 32) uint8 node descriptors (node 0 = root,
    unused), ``children`` (n_nodes, k) int32 child node ids (-1 = none), ``word_of_node``
    (n_nodes,) int32 (-1 for inner nodes), ``idf`` (n_words,) float32.
    """

    def __init__(self, centres: np.ndarray, children: np.ndarray, word_of_node: np.ndarray, idf: np.ndarray,
                 k: int, levels: int, n_train_images: int = 0, n_train_descriptors: int = 0,
                 sources: Sequence[str] = ()) -> None:
        self.centres = np.asarray(centres, np.uint8)
        self.children = np.asarray(children, np.int32)
        self.word_of_node = np.asarray(word_of_node, np.int32)
        self.idf = np.asarray(idf, np.float32)
        self.k, self.levels = int(k), int(levels)
        self.n_train_images, self.n_train_descriptors = int(n_train_images), int(n_train_descriptors)
        self.sources = tuple(str(s) for s in sources)
        """What it was trained on (``name:count`` per image source), when known."""

    @property
    def n_words(self) -> int:
        return len(self.idf)

    def quantize(self, desc: np.ndarray) -> np.ndarray:
        """Word ids (M,) int64 of descriptors (M, 32) uint8, by descending the tree (DBoW2's transform).

        All descriptors descend one level at a time together: each one's Hamming distances to its
        node's k children (XOR + popcount), the nearest child taken (the first one on ties).
        """
        desc = np.asarray(desc, np.uint8)
        if len(desc) == 0:
            return np.zeros(0, np.int64)
        node = np.zeros(len(desc), np.int64)
        for _ in range(self.levels):
            inner = np.nonzero(self.word_of_node[node] < 0)[0]
            if not len(inner):
                break
            ch = self.children[node[inner]]  # (m, k), -1 = no child
            d = np.bitwise_count(desc[inner, None, :] ^ self.centres[np.maximum(ch, 0)]).sum(axis=2, dtype=np.int32)
            d[ch < 0] = np.iinfo(np.int32).max
            node[inner] = ch[np.arange(len(inner)), np.argmin(d, axis=1)]
        return self.word_of_node[node].astype(np.int64)

    def tf_idf(self, words: np.ndarray) -> np.ndarray:
        """Dense (n_words,) float32 TF-IDF vector of an image's word ids (M,), L1-normalised (zeros if M = 0)."""
        v = np.bincount(np.asarray(words, np.int64), minlength=self.n_words).astype(np.float64)
        if v.sum() == 0:
            return np.zeros(self.n_words, np.float32)
        v = v / v.sum() * self.idf
        s = v.sum()
        return (v / s if s > 0 else v).astype(np.float32)

    def transform(self, desc: np.ndarray) -> np.ndarray:
        """Descriptors (M, 32) uint8 -> L1-normalised TF-IDF vector (n_words,) float32."""
        return self.tf_idf(self.quantize(desc))

    def save(self, path: str | Path) -> None:
        """Write a .npz with every array and the parameters."""
        np.savez_compressed(
            path, centres=self.centres, children=self.children, word_of_node=self.word_of_node, idf=self.idf,
            params=np.array([self.k, self.levels, self.n_train_images, self.n_train_descriptors], np.int64),
            sources=np.array(self.sources, dtype=str),
        )

    @classmethod
    def load(cls, path: str | Path) -> "OrbVocabulary":
        with np.load(path) as z:
            k, levels, n_img, n_desc = (int(x) for x in z["params"])
            sources = z["sources"].tolist() if "sources" in z.files else ()
            return cls(z["centres"], z["children"], z["word_of_node"], z["idf"], k, levels, n_img, n_desc, sources)


def train_vocabulary(
    images: Iterable[np.ndarray],
    k: int = DEFAULT_K,
    levels: int = DEFAULT_LEVELS,
    n_features: int = DEFAULT_FEATURES,
    seed: int = 0,
    iters: int = 10,
) -> OrbVocabulary:
    """Learn a vocabulary tree (k-majority, branching k, depth levels) and idf weights from images (H, W, 3) uint8."""
    per_image = [orb_descriptors(im, n_features) for im in images]
    per_image = [d for d in per_image if len(d)]
    if not per_image:
        raise ValueError("no ORB descriptors in the training images")
    desc = np.concatenate(per_image)
    bits = _bits(desc)
    rng = np.random.default_rng(seed)
    centres, children, word_of_node = [np.zeros(256, np.float32)], [[-1] * k], [-1]
    # Breadth-first: (node id, member indices, depth).
    frontier = [(0, np.arange(len(desc)), 0)]
    while frontier:
        nxt = []
        for node, members, depth in frontier:
            C, lab = _k_majority(bits[members], k, rng, iters)
            for j in range(len(C)):
                child = len(centres)
                centres.append(C[j])
                children.append([-1] * k)
                word_of_node.append(-1)
                children[node][j] = child
                sub = members[lab == j]
                if depth + 1 < levels and len(sub) > k:
                    nxt.append((child, sub, depth + 1))
                else:
                    word_of_node[child] = -2  # leaf, numbered below
        frontier = nxt
    word_of_node = np.array(word_of_node, np.int32)
    leaves = np.nonzero(word_of_node == -2)[0]
    word_of_node[leaves] = np.arange(len(leaves))
    centres_u8 = np.packbits(np.stack(centres).astype(np.uint8), axis=1)
    voc = OrbVocabulary(centres_u8, np.array(children, np.int32), word_of_node, np.ones(len(leaves), np.float32), k, levels,
                        len(per_image), len(desc))
    # idf from the training images themselves (DBoW2: n_w = images containing w).
    n_w = np.zeros(len(leaves))
    for d in per_image:
        n_w[np.unique(voc.quantize(d))] += 1
    voc.idf = np.log(len(per_image) / np.maximum(n_w, 1)).astype(np.float32)
    log.info("ORB vocabulary: %d words (k=%d, L=%d) from %d descriptors of %d images",
             voc.n_words, k, levels, len(desc), len(per_image))
    return voc


def l1_score(v1: np.ndarray, v2: np.ndarray) -> float:
    """DBoW2's L1 score of two non-negative BoW vectors: 1 - 0.5 |v1/|v1|_1 - v2/|v2|_1|_1 (0 if either is empty)."""
    a, b = np.asarray(v1, np.float64), np.asarray(v2, np.float64)
    sa, sb = a.sum(), b.sum()
    if sa <= 0 or sb <= 0:
        return 0.0
    return float(1.0 - 0.5 * np.abs(a / sa - b / sb).sum())


# ----------------------------------------------------------------------------------------------
# Default vocabulary (committed under weights/; trained and cached when absent)

SHARED = shared_dir()
PROJECT_VOCABULARY = project_weights_dir() / f"orb_vocab_k{DEFAULT_K}_L{DEFAULT_LEVELS}.npz"
"""The committed default vocabulary (``semslam train vocabulary`` rebuilds it; weights/MODEL_CARD.md)."""


def default_training_images(max_per_source: int = 60) -> tuple[list[np.ndarray], list[str]]:
    """Images of ../shared (KITTI 07, NYU, TUM fr1) plus synthetic room frames; never the RTAB-Map loop set.

    Returns (images (H, W, 3) uint8 RGB, source labels with counts).
    """
    sources = [
        ("kitti07", sorted((SHARED / "data/kitti_odometry_07_f0000-0159").rglob("image_0/*.png"))),
        ("nyu", sorted((SHARED / "data/nyu_depth_v2_samples/densedepth_examples_rgb_only").glob("*.png"))),
        ("tum_fr1", sorted((SHARED / "data/tum_rgbd_fr1_frames_slambook2").rglob("*.png"))),
    ]
    images, labels = [], []
    for name, paths in sources:
        if "depth" in name:
            continue
        paths = [p for p in paths if "depth" not in p.name]
        if len(paths) > max_per_source:
            paths = [paths[i] for i in np.linspace(0, len(paths) - 1, max_per_source).astype(int)]
        n = 0
        for p in paths:
            im = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if im is not None:
                images.append(cv2.cvtColor(im, cv2.COLOR_BGR2RGB))
                n += 1
        if n:
            labels.append(f"{name}:{n}")
    try:
        from slam.datasets import build_dataset

        ds = build_dataset("synthetic", None, n_frames=40, trajectory="loop", width=320, height=240)
        for i in range(0, len(ds), 2):
            images.append(ds[i].rgb)
        labels.append(f"synthetic:{(len(ds) + 1) // 2}")
    except Exception as e:  # pragma: no cover - the synthetic scene is optional
        log.warning("no synthetic training frames: %s", e)
    return images, labels


def train_default_vocabulary(k: int = DEFAULT_K, levels: int = DEFAULT_LEVELS, seed: int = 0) -> OrbVocabulary:
    """Train the default vocabulary on ``default_training_images()`` (never the RTAB-Map loop set)."""
    images, labels = default_training_images()
    if not images:
        raise ValueError("no training images (../shared/data is absent and the synthetic scene failed)")
    voc = train_vocabulary(images, k, levels, seed=seed)
    voc.sources = tuple(labels)
    return voc


def default_vocabulary(k: int = DEFAULT_K, levels: int = DEFAULT_LEVELS, cache_dir: str | Path | None = None) -> OrbVocabulary:
    """The default vocabulary: the committed ``PROJECT_VOCABULARY`` (for the default k and levels),
    else one loaded from ~/.cache/semslam/ (or cache_dir), else trained and cached there."""
    if (k, levels) == (DEFAULT_K, DEFAULT_LEVELS) and PROJECT_VOCABULARY.is_file():
        return OrbVocabulary.load(PROJECT_VOCABULARY)
    cache = Path(cache_dir or os.environ.get("SEMSLAM_CACHE", Path.home() / ".cache" / "semslam"))
    images, labels = default_training_images()
    tag = hashlib.sha1(f"{k}-{levels}-{DEFAULT_FEATURES}-{','.join(labels)}".encode()).hexdigest()[:10]
    path = cache / f"orb_vocab_k{k}_L{levels}_{tag}.npz"
    if path.is_file():
        return OrbVocabulary.load(path)
    voc = train_vocabulary(images, k, levels)
    voc.sources = tuple(labels)
    try:
        cache.mkdir(parents=True, exist_ok=True)
        voc.save(path)
    except OSError as e:  # pragma: no cover
        log.warning("could not cache the vocabulary at %s: %s", path, e)
    return voc


# ----------------------------------------------------------------------------------------------
# Place encoder


class BowDatabase:
    """Inverted file of L1-normalised BoW vectors: per word, the rows holding it and their weights.

    ``query`` gathers the postings of the query's words and sums min(a_w, b_w) per row with one
    ``bincount`` (DBoW2's L1 score, no loop over keyframes).
    """

    def __init__(self, n_words: int) -> None:
        self.n_words = int(n_words)
        self._post_rows = [np.zeros(0, np.int64) for _ in range(self.n_words)]
        self._post_vals = [np.zeros(0, np.float32) for _ in range(self.n_words)]
        self._post_n = np.zeros(self.n_words, np.int64)
        self._ids = np.zeros(64, np.int64)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """Bytes of the postings (row int64 + weight float32 per stored word) and ids."""
        return int(self._post_n.sum()) * 12 + self._n * 8

    @staticmethod
    def _normalised(descriptor: np.ndarray) -> np.ndarray:
        v = np.asarray(descriptor, np.float32).reshape(-1)
        s = float(v.sum())
        return v / s if s > 0 else v

    def add(self, kf_id: int, descriptor: np.ndarray) -> None:
        """Store a BoW vector (n_words,) (normalised here)."""
        v = self._normalised(descriptor)
        if len(v) != self.n_words:
            raise ValueError(f"descriptor has {len(v)} words, the vocabulary {self.n_words}")
        row = self._n
        if row == len(self._ids):
            self._ids = np.concatenate([self._ids, np.zeros(len(self._ids), np.int64)])
        self._ids[row] = kf_id
        for w in np.nonzero(v)[0]:
            n = self._post_n[w]
            if n == len(self._post_rows[w]):
                cap = max(8, 2 * n)
                self._post_rows[w] = np.resize(self._post_rows[w], cap)
                self._post_vals[w] = np.resize(self._post_vals[w], cap)
            self._post_rows[w][n] = row
            self._post_vals[w][n] = v[w]
            self._post_n[w] = n + 1
        self._n += 1

    def add_many(self, kf_ids: Sequence[int] | np.ndarray, descriptors: np.ndarray) -> None:
        """Store B vectors (B, n_words) at once (one pass over the touched words, not over keyframes)."""
        V = np.asarray(descriptors, np.float32)
        if V.ndim != 2 or V.shape[1] != self.n_words:
            raise ValueError(f"descriptors must be (B, {self.n_words}), got {V.shape}")
        s = V.sum(1, keepdims=True)
        V = np.where(s > 0, V / np.where(s > 0, s, 1), V)
        B = len(V)
        while self._n + B > len(self._ids):
            self._ids = np.concatenate([self._ids, np.zeros(len(self._ids), np.int64)])
        self._ids[self._n : self._n + B] = np.asarray(kf_ids, np.int64)
        r, w = np.nonzero(V)
        order = np.argsort(w, kind="stable")
        r, w = r[order], w[order]
        vals = V[r, w]
        r = r + self._n
        bounds = np.r_[0, np.nonzero(np.diff(w))[0] + 1, len(w)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            if a == b:
                continue
            word = w[a]
            n = self._post_n[word]
            need = n + (b - a)
            if need > len(self._post_rows[word]):
                cap = max(8, 2 * need)
                self._post_rows[word] = np.resize(self._post_rows[word], cap)
                self._post_vals[word] = np.resize(self._post_vals[word], cap)
            self._post_rows[word][n:need] = r[a:b]
            self._post_vals[word][n:need] = vals[a:b]
            self._post_n[word] = need
        self._n += B

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(kf_ids (N,) int64 in insertion order, L1 scores (N,) float32 in [0, 1]) of every stored row."""
        if self._n == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        q = self._normalised(descriptor)
        words = np.nonzero(q)[0]
        words = words[self._post_n[words] > 0]
        if len(words) == 0:
            return self._ids[: self._n].copy(), np.zeros(self._n, np.float32)
        counts = self._post_n[words]
        rows = np.concatenate([self._post_rows[w][:c] for w, c in zip(words, counts)])
        vals = np.concatenate([self._post_vals[w][:c] for w, c in zip(words, counts)])
        qv = np.repeat(q[words], counts)
        scores = np.bincount(rows, weights=np.minimum(vals, qv), minlength=self._n)
        return self._ids[: self._n].copy(), scores.astype(np.float32)


class OrbBowPlaceEncoder:
    """The ``PlaceEncoder`` of loop closing backed by an ORB bag of words (DBoW2 L1 score).

    ``encode(rgb)``: (n_words,) float32 L1-normalised TF-IDF vector; ``add`` stores it in the
    inverted file (``BowDatabase``); ``query`` returns (kf_ids (N,) int64 in insertion order,
    scores (N,) float32 in [0, 1]). Measured with the default vocabulary (9982 words): RTAB-Map
    corridor loops median 0.14 against 0.07 for other pairs (99th percentile 0.15; 100 % precision
    above 0.18); synthetic room loop 0.30 against 0.10-0.13. The covisibility-relative threshold of
    loop closing separates them; a LoopClosingConfig.min_score of about 0.1 is a safe floor.
    """

    def __init__(self, vocabulary: OrbVocabulary | None = None, n_features: int = DEFAULT_FEATURES) -> None:
        self.voc = vocabulary if vocabulary is not None else default_vocabulary()
        self.n_features = n_features
        self.db = BowDatabase(self.voc.n_words)

    def __len__(self) -> int:
        return len(self.db)

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        """Image (H, W, 3) uint8 RGB -> (n_words,) float32 TF-IDF vector."""
        return self.voc.transform(orb_descriptors(rgb, self.n_features))

    def add(self, kf_id: int, descriptor: np.ndarray) -> None:
        self.db.add(kf_id, descriptor)

    def query(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.db.query(descriptor)


def bow_score_matrix(vectors: Sequence[np.ndarray]) -> np.ndarray:
    """(N, N) L1 scores of N BoW vectors through a database holding all of them (row i = vector i querying)."""
    db = BowDatabase(len(vectors[0]))
    db.add_many(np.arange(len(vectors)), np.stack(vectors))
    return np.stack([db.query(v)[1] for v in vectors])
