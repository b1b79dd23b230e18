"""ORB bag of words (slam.bow): TF-IDF and the DBoW2 L1 score against hand-computed values, the
inverted-file query against per-pair scores, save/load, and real loops on the RTAB-Map samples."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam.bow import (
    BowDatabase, OrbBowPlaceEncoder, OrbVocabulary, bow_score_matrix, l1_score, orb_descriptors, train_vocabulary,
)
from slam.loop_closing import PlaceEncoder
from slam.paths import shared_dir

SHARED = shared_dir()
RTABMAP = SHARED / "data" / "rtabmap_loop_closure_samples"
KITTI = SHARED / "data" / "kitti_odometry_07_f0000-0159"


def tiny_vocabulary() -> OrbVocabulary:
    """Three words, one level: all-zero bits, all-one bits, first half ones; idf 1, 0.5, 2."""
    centres = np.zeros((4, 32), np.uint8)
    centres[2] = 0xFF
    centres[3, :16] = 0xFF
    children = np.array([[1, 2, 3], [-1] * 3, [-1] * 3, [-1] * 3], np.int32)
    return OrbVocabulary(centres, children, np.array([-1, 0, 1, 2]), np.array([1.0, 0.5, 2.0]), k=3, levels=1)


def desc_of_words(words) -> np.ndarray:
    """Descriptors near each word's centre (a few bits flipped)."""
    d = tiny_vocabulary().centres[np.asarray(words) + 1].copy()
    d[:, 0] ^= 0b101
    return d


def test_tf_idf_and_l1_score_by_hand():
    voc = tiny_vocabulary()
    np.testing.assert_array_equal(voc.quantize(desc_of_words([0, 0, 1, 2])), [0, 0, 1, 2])
    a = voc.transform(desc_of_words([0, 0, 1, 2]))
    # tf (1/2, 1/4, 1/4) x idf (1, 1/2, 2) = (1/2, 1/8, 1/2), L1-normalised by 9/8.
    np.testing.assert_allclose(a, [4 / 9, 1 / 9, 4 / 9], rtol=1e-6)
    b = voc.transform(desc_of_words([1, 1, 2]))
    np.testing.assert_allclose(b, [0, 1 / 3, 2 / 3], rtol=1e-6)
    # 1 - 0.5 (4/9 + 2/9 + 2/9) = 5/9 = sum of minima 0 + 1/9 + 4/9.
    assert l1_score(a, b) == pytest.approx(5 / 9)
    assert l1_score(a, a) == pytest.approx(1.0)
    assert l1_score(a, np.zeros(3)) == 0.0
    # Unnormalised inputs give the same score (DBoW2 normalises first).
    assert l1_score(3 * a, 0.5 * b) == pytest.approx(5 / 9)
    db = BowDatabase(3)
    db.add(7, a)
    db.add(9, b)
    ids, s = db.query(a)
    np.testing.assert_array_equal(ids, [7, 9])
    np.testing.assert_allclose(s, [1.0, 5 / 9], rtol=1e-6)
    assert voc.transform(np.zeros((0, 32), np.uint8)).sum() == 0


def test_query_equals_per_pair_scores():
    rng = np.random.default_rng(0)
    W = 200
    vecs = []
    for _ in range(30):
        v = np.zeros(W, np.float32)
        words = rng.choice(W, rng.integers(1, 40), replace=False)
        v[words] = rng.random(len(words)).astype(np.float32)
        vecs.append(v)
    S = bow_score_matrix(vecs)
    ref = np.array([[l1_score(a, b) for b in vecs] for a in vecs])
    np.testing.assert_allclose(S, ref, atol=1e-6)
    np.testing.assert_allclose(np.diag(S), 1.0, atol=1e-6)
    assert np.allclose(S, S.T, atol=1e-6)


@pytest.fixture(scope="module")
def kitti_vocabulary():
    """k = 10, L = 3 on 20 KITTI 07 frames (not the evaluation images), 500 ORB features each."""
    import cv2

    kitti = sorted(KITTI.rglob("image_0/*.png"))
    if not kitti:
        pytest.skip(f"KITTI 07 frames not found at {KITTI}")
    return train_vocabulary([cv2.imread(str(p)) for p in kitti[::8]], k=10, levels=3, n_features=500)


def test_trained_vocabulary_idf_and_save_load(kitti_vocabulary, tmp_path):
    voc = kitti_vocabulary
    assert 100 < voc.n_words <= 1000 and voc.n_train_images == 20
    assert (voc.idf >= 0).all() and (voc.idf <= math.log(20) + 1e-6).all()
    voc.save(tmp_path / "voc.npz")
    back = OrbVocabulary.load(tmp_path / "voc.npz")
    assert (back.n_words, back.k, back.levels) == (voc.n_words, 10, 3)
    d = np.random.default_rng(1).integers(0, 256, (50, 32), dtype=np.uint8)
    np.testing.assert_array_equal(back.quantize(d), voc.quantize(d))
    np.testing.assert_array_equal(back.idf, voc.idf)


@pytest.fixture(scope="module")
def rtabmap():
    if not (RTABMAP / "samples_GT.bmp").is_file():
        pytest.skip(f"RTAB-Map loop samples not found at {RTABMAP}")
    from nets.eval_loops import load_loop_dataset

    return load_loop_dataset(RTABMAP)


def test_identical_images_score_one_and_protocol(kitti_vocabulary, rtabmap):
    rgbs, _ = rtabmap
    enc = OrbBowPlaceEncoder(kitti_vocabulary, n_features=500)
    assert isinstance(enc, PlaceEncoder)
    enc.add(10, enc.encode(rgbs[0]))
    enc.add(11, enc.encode(rgbs[40]))
    ids, s = enc.query(enc.encode(rgbs[0].copy()))
    np.testing.assert_array_equal(ids, [10, 11])
    assert s[0] == pytest.approx(1.0, abs=1e-6) and s[1] < 0.5


def test_rtabmap_loops_with_a_vocabulary_from_kitti(kitti_vocabulary, rtabmap):
    """A small vocabulary learnt on KITTI 07 (other images) finds the RTAB-Map loops well above chance."""
    from nets.eval_loops import average_precision, candidate_mask

    rgbs, gt = rtabmap
    enc = OrbBowPlaceEncoder(kitti_vocabulary, n_features=500)
    S = bow_score_matrix([enc.encode(r) for r in rgbs])
    m = candidate_mask(len(rgbs), 10)
    assert average_precision(S[m], gt[m]) > 0.25  # chance 0.084


def test_the_default_vocabulary_is_committed_and_never_saw_the_rtabmap_set():
    from app.config import load_config
    from app.pipeline import build_place_encoder
    from slam.bow import PROJECT_VOCABULARY, default_vocabulary

    voc = default_vocabulary()
    assert PROJECT_VOCABULARY.is_file() and PROJECT_VOCABULARY.stat().st_size < 1_000_000
    assert (voc.k, voc.levels, voc.n_words) == (10, 4, 9982)
    assert voc.sources == ("kitti07:60", "nyu:12", "tum_fr1:12", "synthetic:20")
    assert voc.n_train_images == sum(int(s.split(":")[1]) for s in voc.sources)
    enc = build_place_encoder(load_config())  # loops.encoder: auto
    assert isinstance(enc, OrbBowPlaceEncoder) and np.array_equal(enc.voc.centres, voc.centres)


def test_rtabmap_loops_with_the_default_vocabulary(rtabmap):
    """The default proposer on the real corridor loops: measured AP 0.650, max recall@100%P 0.259."""
    from nets.eval_loops import average_precision, candidate_mask, max_recall_at_full_precision
    from slam.bow import default_vocabulary

    rgbs, gt = rtabmap
    enc = OrbBowPlaceEncoder(default_vocabulary())
    S = bow_score_matrix([enc.encode(r) for r in rgbs])
    m = candidate_mask(len(rgbs), 10)
    assert average_precision(S[m], gt[m]) == pytest.approx(0.650, abs=0.005)
    assert max_recall_at_full_precision(S[m], gt[m]) == pytest.approx(0.259, abs=0.01)


def test_bow_imports_no_torch():
    code = "import sys, slam.bow, slam.loop_closing; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


def test_add_many_equals_add():
    rng = np.random.default_rng(2)
    V = (rng.random((12, 50)) * (rng.random((12, 50)) < 0.3)).astype(np.float32)
    one, many = BowDatabase(50), BowDatabase(50)
    for i, v in enumerate(V[:5]):
        one.add(i, v)
    many.add_many(np.arange(5), V[:5])
    for i, v in enumerate(V[5:]):
        one.add(5 + i, v)
    many.add_many(np.arange(5, 12), V[5:])
    for v in V:
        np.testing.assert_array_equal(one.query(v)[0], many.query(v)[0])
        np.testing.assert_allclose(one.query(v)[1], many.query(v)[1], atol=1e-6)
