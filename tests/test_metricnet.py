"""MetricNet: CWM and SMM against hand-computed values, the trunk's shapes, the place database,
a training step, the loop metrics, and real loop detection on RTAB-Map's corridor samples."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from nets.eval_loops import (
    average_precision,
    candidate_mask,
    eval_loops,
    max_recall_at_full_precision,
    pr_curve,
)
from nets.metricnet import (
    MetricNet,
    channel_weighting,
    channel_weights,
    cosine_matrix,
    crop_to_grid,
    euclidean_similarity,
    matrix_score,
    parse_variant,
    patch_vectors,
    smm_terms,
)
from nets.place_db import MetricNetPlaceEncoder, PlaceDatabase, fit_pca_basis
from nets.train_metricnet import (
    MetricNetTrainConfig,
    PairSource,
    _PairTrainer,
    bce_loss,
    build_training,
    split_trunk,
    train_metricnet,
)
from slam.errors import ConfigError
from slam.paths import shared_dir

torch.set_num_threads(1)
SHARED = shared_dir()
RTABMAP = SHARED / "data" / "rtabmap_loop_closure_samples"
MOBILENET = SHARED / "weights" / "imagenet_mobilenet_v2" / "mobilenet_v2_imagenet_features.pth"

E1 = math.e - 1.0
# A 4x4 similarity matrix worked by hand below (M_22 = 0.25 makes k_2 = 0).
M_HAND = torch.tensor(
    [
        [0.9, 0.2, 0.1, 0.3],
        [0.2, 0.8, 0.4, 0.1],
        [0.3, 0.2, 0.25, 0.6],
        [0.1, 0.3, 0.2, 0.7],
    ],
    dtype=torch.float64,
)


# ---------------------------------------------------------------------------------------------- CWM


def test_cwm_weights_by_hand_including_a_channel_without_positive_response():
    F = torch.tensor(
        [
            [[1.0, -1.0], [0.0, 0.0]],  # 1 positive pixel of 4: T = 0.25
            [[1.0, 2.0], [3.0, 4.0]],  # all positive: T = 1
            [[0.0, -1.0], [-2.0, 0.0]],  # none positive: T = 0 -> W = 0
        ]
    )[None]
    W = channel_weights(F)
    # sum T = 1.25: W_0 = log(1.25 / 0.25) = log 5, W_1 = log(1.25), W_2 = 0.
    assert torch.allclose(W, torch.tensor([[math.log(5.0), math.log(1.25), 0.0]]), atol=1e-6)
    Fw = channel_weighting(F)
    assert torch.allclose(Fw[0, 0], F[0, 0] * math.log(5.0))
    assert torch.allclose(Fw[0, 1], F[0, 1] * math.log(1.25))
    assert torch.all(Fw[0, 2] == 0)


def test_cwm_is_per_image_and_has_no_gradient_through_the_weights():
    F = torch.rand(2, 5, 3, 3, requires_grad=True)
    F2 = F.detach().clone()
    F2[1, 0] = -1.0  # image 1, channel 0 never fires
    W = channel_weights(F2)
    assert W[1, 0] == 0 and W[0, 0] > 0
    channel_weighting(F).sum().backward()
    assert torch.allclose(F.grad, channel_weights(F.detach())[..., None, None].expand_as(F))


# ---------------------------------------------------------------------------------------------- SMM


def test_crop_to_grid_and_patch_order():
    F = torch.arange(14 * 19, dtype=torch.float32).view(1, 1, 14, 19)
    c2 = crop_to_grid(F, 2)
    assert c2.shape[-2:] == (14, 18) and torch.equal(c2, F[..., :, :18])  # last column dropped
    c3 = crop_to_grid(F, 3)
    assert c3.shape[-2:] == (12, 18) and torch.equal(c3, F[..., 1:13, :18])
    P = patch_vectors(torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]]), 2)
    assert torch.equal(P, torch.tensor([[[1.0], [2.0], [3.0], [4.0]]]))  # row-major patches
    with pytest.raises(ConfigError):
        crop_to_grid(torch.zeros(1, 1, 2, 5), 3)


def test_similarity_matrix_is_the_patch_cosine():
    f0 = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    f1 = torch.tensor([[1.0, 1.0], [0.0, 2.0]])
    M = cosine_matrix(f0, f1)
    r = 1 / math.sqrt(2)
    assert torch.allclose(M, torch.tensor([[r, 0.0], [r, 1.0]]), atol=1e-6)


def test_smm_terms_by_hand():
    t = smm_terms(M_HAND)
    diag = torch.tensor([0.9, 0.8, 0.25, 0.7], dtype=torch.float64)
    # S_dia = 2.65 / 4; off-diagonal sum = 0.6 + 0.7 + 1.1 + 0.6 = 3.0 -> S_off = 3.0 / 12.
    assert t["s_dia"].item() == pytest.approx(0.6625)
    assert t["s_off"].item() == pytest.approx(0.25)
    assert t["d"].item() == pytest.approx(0.4125)
    assert t["alpha"].item() == pytest.approx((math.exp(0.4125) - 1) / E1)
    # gamma_i = (row i off-diagonal sum + column i off-diagonal sum) / 6.
    gamma = torch.tensor([(0.6 + 0.6) / 6, (0.7 + 0.7) / 6, (1.1 + 0.7) / 6, (0.6 + 1.0) / 6], dtype=torch.float64)
    assert torch.allclose(t["gamma"], gamma)
    k = torch.tensor([0.9 - 0.2, 0.8 - 1.4 / 6, 0.0, 0.7 - 1.6 / 6], dtype=torch.float64)  # M_22 < gamma_2
    assert torch.allclose(t["k"], k)
    assert torch.allclose(t["omega"], k / k.sum()) and t["omega"].sum().item() == pytest.approx(1.0)
    expected = (math.exp(0.4125) - 1) / E1 * float((k * diag).sum() / k.sum())
    assert t["score"].item() == pytest.approx(expected)
    assert matrix_score(M_HAND, "metricnet").item() == pytest.approx(expected)


def test_ablation_variants_by_hand():
    diag = torch.tensor([0.9, 0.8, 0.25, 0.7], dtype=torch.float64)
    t = smm_terms(M_HAND)
    assert matrix_score(M_HAND, "omega").item() == pytest.approx(t["alpha"].item() * 2.65 / 4)
    assert matrix_score(M_HAND, "alpha").item() == pytest.approx(1 / (1 + math.exp(-0.4125)) * float((t["omega"] * diag).sum()))
    assert matrix_score(M_HAND, "ave_simi").item() == pytest.approx((2.65 + 3.0) / 16)
    # Euclidean: a = (3, 0), b = (0, 4): |a - b| = 5, |a| + |b| = 7.
    s = euclidean_similarity(torch.tensor(0.0), torch.tensor(3.0), torch.tensor(4.0))
    assert s.item() == pytest.approx(2 / 7, abs=1e-6)
    assert parse_variant("metricnet_3x3") == ("metricnet", 3) and parse_variant("ave_simi") == ("ave_simi", 2)
    with pytest.raises(ConfigError):
        parse_variant("pairwise_3x3")


def test_alpha_is_zero_when_off_diagonal_dominates():
    M = torch.full((4, 4), 0.7, dtype=torch.float64)
    M.fill_diagonal_(0.6)  # d = -0.1
    t = smm_terms(M)
    assert t["d"].item() == pytest.approx(-0.1) and t["alpha"].item() == 0.0 and t["score"].item() == 0.0


def test_all_k_zero_gives_score_zero():
    for M in (torch.full((4, 4), 0.5), torch.full((9, 9), 0.6).fill_diagonal_(0.2)):
        t = smm_terms(M)
        assert torch.all(t["k"] == 0) and torch.all(t["omega"] == 0)
        assert t["score"].item() == 0.0 and t["alpha"].item() == 0.0


def test_identical_inputs():
    # Patches with disjoint supports: M = I, S_off = 0, d = 1, alpha = 1, S = 1.
    f = torch.zeros(4, 8)
    for i in range(4):
        f[i, 2 * i : 2 * i + 2] = torch.tensor([1.0, 3.0])
    M = cosine_matrix(f, f)
    assert torch.allclose(M, torch.eye(4)) and matrix_score(M).item() == pytest.approx(1.0)
    # Generic identical inputs: the omega-weighted diagonal is 1 and S = alpha(d = 1 - S_off).
    g = torch.rand(4, 30)
    t = smm_terms(cosine_matrix(g, g))
    assert float((t["omega"] * t["k"].new_ones(4)).sum()) == pytest.approx(1.0)
    assert t["score"].item() == pytest.approx((math.exp(1 - t["s_off"].item()) - 1) / E1, rel=1e-5)


# ---------------------------------------------------------------------------------------------- trunk


@pytest.fixture(scope="module")
def alexnet_random():
    torch.manual_seed(0)
    return MetricNet("alexnet", weights="random").eval()


def test_alexnet_trunk_shapes(alexnet_random):
    net = alexnet_random
    assert not net.pretrained and "RANDOM" in net.label()
    x = torch.rand(2, 3, 240, 320)
    with torch.no_grad():
        F = net.extract(x)
        assert F.shape == (2, 256, 14, 19) and F.min() >= 0
        P = net.describe(x)
        assert P.shape == (2, 4, 256 * 7 * 9)  # cropped to 14 x 18
        out = net(x[:1], x[1:])
    assert out["score"].shape == (1,) and out["matrix"].shape == (1, 4, 4)
    assert 0.0 <= out["score"].item() <= 1.0
    assert sum(p.numel() for p in net.parameters()) == 2_469_696  # the seed's 2.47 M


def test_mobilenet_layer_option_and_missing_weights():
    net = MetricNet("mobilenet_v2", "features.4", weights="random")
    with torch.no_grad():
        assert net.extract(torch.rand(1, 3, 240, 320)).shape == (1, 32, 30, 40)
    with pytest.raises(ConfigError):
        MetricNet("mobilenet_v2", "features.19", weights="random")
    with pytest.raises(ConfigError):
        MetricNet("alexnet", weights="/nonexistent/alexnet.pth")


# ---------------------------------------------------------------------------------------------- database


@pytest.mark.parametrize("variant", ["metricnet", "omega", "alpha", "ave_simi", "pairwise", "euclidean"])
def test_database_query_equals_per_pair_scores(variant):
    torch.manual_seed(1)
    P = 1 if variant in ("pairwise", "euclidean") else 4
    desc = torch.rand(7, P, 40) * (torch.rand(7, P, 40) > 0.5)
    net = MetricNet.__new__(MetricNet)  # only the score formula is needed
    torch.nn.Module.__init__(net)
    net.variant, net.grid = variant, 2
    db = PlaceDatabase(variant)
    for k in range(7):
        db.add(100 + k, desc[k].numpy())
    ids, scores = db.query(desc[3].numpy())
    assert ids.dtype == np.int64 and np.array_equal(ids, np.arange(100, 107))
    per_pair = np.array([net.score(desc[3:4], desc[k : k + 1]).item() for k in range(7)])
    # Euclidean from cosines loses precision near distance 0 (sqrt of a float32 rounding error).
    np.testing.assert_allclose(scores, per_pair, atol=1e-3 if variant == "euclidean" else 1e-5)
    assert scores.argmax() == 3

    half = PlaceDatabase(variant, "float16")
    half.add_many(np.arange(7), desc.numpy())
    np.testing.assert_allclose(half.query(desc[3].numpy())[1], scores, atol=5e-3)
    assert half.nbytes_per_keyframe < db.nbytes_per_keyframe


def test_encoder_end_to_end_and_pca():
    from slam.loop_closing import PlaceEncoder

    torch.manual_seed(0)
    enc = MetricNetPlaceEncoder(MetricNet("mobilenet_v2", "features.4", weights="random"))
    assert isinstance(enc, PlaceEncoder)
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (90, 120, 3), dtype=np.uint8) for _ in range(4)]
    descs = enc.encode_batch(imgs)
    assert descs.shape == (4, 4, 32 * 15 * 20) and descs.dtype == np.float32
    np.testing.assert_allclose(enc.encode(imgs[2]), descs[2], atol=1e-5)
    for k, d in enumerate(descs):
        enc.add(10 + k, d)
    ids, scores = enc.query(descs[2])
    assert ids.tolist() == [10, 11, 12, 13] and scores.shape == (4,) and scores.argmax() == 2
    basis = fit_pca_basis(descs.reshape(-1, descs.shape[-1]), 8)
    assert basis.shape == (descs.shape[-1], 8)
    np.testing.assert_allclose(basis.T @ basis, np.eye(8), atol=1e-4)
    enc.pca_basis = torch.from_numpy(basis)
    assert enc.encode(imgs[0]).shape == (4, 8)


# ---------------------------------------------------------------------------------------------- training


def test_one_training_step_lowers_the_loss():
    cfg = MetricNetTrainConfig(backbone="mobilenet_v2", layer="features.4", weights="random", trainable_blocks=2, lr=1e-3)
    model, opt, _ = build_training(cfg)
    start = split_trunk(model.trunk, 2)
    assert start == 3  # features.3 and .4 are trained, features.0..2 cached
    torch.manual_seed(0)
    trainer = _PairTrainer(model, start, torch.rand(6, 3, 60, 80), "cpu")
    pairs = torch.tensor([[0, 1], [2, 3], [4, 5], [0, 5]])
    labels = torch.tensor([1.0, 1.0, 0.0, 0.0])
    trainer.suffix.train()
    loss0 = bce_loss(trainer.scores(pairs), labels)
    opt.zero_grad()
    loss0.backward()
    opt.step()
    with torch.no_grad():
        loss1 = bce_loss(trainer.scores(pairs), labels)
    assert loss1.item() < loss0.item()


def test_train_metricnet_writes_resumable_checkpoints(tmp_path):
    src = PairSource(kind="poses", dataset="synthetic", path=None, options={"n_frames": 32, "width": 64, "height": 48})
    base = dict(
        backbone="mobilenet_v2", layer="features.4", weights="random", trainable_blocks=1, sources=[src],
        same_max_dist_m=0.5, same_max_angle_deg=30, diff_min_dist_m=1.5, val_block_frames=8, val_every_k_blocks=3,
        batch_size=32, max_pairs=128, input_hw=(48, 64), out_dir=str(tmp_path),
    )
    best = train_metricnet(MetricNetTrainConfig(epochs=1, **base), progress=False)
    last = torch.load(tmp_path / "last.pt", weights_only=True)
    assert best.is_file() and set(last) >= {"model", "optimizer", "lr_scheduler", "epoch", "config"}
    assert last["epoch"] == 0 and last["config"]["layer"] == "features.4"
    train_metricnet(MetricNetTrainConfig(epochs=2, resume=str(tmp_path / "last.pt"), **base), progress=False)
    resumed = torch.load(tmp_path / "last.pt", weights_only=True)
    assert resumed["epoch"] == 1 and [h["epoch"] for h in resumed["history"]] == [-1, 0, 1]


# ---------------------------------------------------------------------------------------------- metrics


def test_pr_metrics_by_hand():
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    labels = np.array([True, False, True, False])
    # Precision 1, 1/2, 2/3, 1/2 at recall 1/2, 1/2, 1, 1: AP = 1/2 * 1 + 1/2 * 2/3.
    assert average_precision(scores, labels) == pytest.approx(0.5 + 1 / 3)
    assert max_recall_at_full_precision(scores, labels) == pytest.approx(0.5)
    # A tie of a positive and a negative is one threshold: precision 1/2 there, then 2/3.
    tied = np.array([0.9, 0.9, 0.5])
    lab = np.array([True, False, True])
    c = pr_curve(tied, lab)
    np.testing.assert_allclose(c["precision"], [0.5, 2 / 3])
    assert average_precision(tied, lab) == pytest.approx(0.25 + 1 / 3)
    assert max_recall_at_full_precision(tied, lab) == 0.0
    assert average_precision(np.array([3.0, 2.0, 1.0]), np.array([True, True, False])) == pytest.approx(1.0)
    m = candidate_mask(14, 10)
    assert m.sum() == 6 and m[11, 0] and not m[10, 0] and not m[0, 11]


# ---------------------------------------------------------------------------------------------- real data


def test_rtabmap_loops_with_imagenet_mobilenet(tmp_path):
    if not (RTABMAP / "samples_GT.bmp").is_file():
        pytest.skip(f"RTAB-Map loop samples not found at {RTABMAP}")
    if not MOBILENET.is_file():
        pytest.skip(f"ImageNet MobileNetV2 weights not found at {MOBILENET}")
    r = eval_loops(RTABMAP, ["metricnet", "metricnet_3x3", "pairwise", "gem", "orb_bow"], "mobilenet_v2", "features.17", tmp_path)
    assert r["n_candidates"] == 2701 and r["n_positives"] == 228  # chance AP = 0.084
    ap = {k: v["ap"] for k, v in r["variants"].items()}
    # Measured: metricnet 0.484, metricnet_3x3 0.522, pairwise 0.498 (2x2 does NOT beat pairwise here).
    assert ap["metricnet"] > 0.46 and ap["metricnet_3x3"] > 0.50
    assert ap["metricnet_3x3"] > ap["pairwise"] + 0.01
    assert r["variants"]["metricnet_3x3"]["max_recall_at_p100"] > 0.15
    # GeM (same ImageNet weights) in the same harness: measured 0.4945.
    assert 0.45 < ap["gem"] < ap["metricnet_3x3"]
    # The SLAM default proposer (loops.encoder: auto = ORB BoW, committed vocabulary) measures best:
    # 0.650 AP, 0.259 max recall at 100 % precision.
    assert ap["orb_bow"] == max(ap.values()) and ap["orb_bow"] > ap["metricnet_3x3"] + 0.1
    assert r["variants"]["orb_bow"]["max_recall_at_p100"] > r["variants"]["metricnet_3x3"]["max_recall_at_p100"]
    assert (tmp_path / "loops_pr.png").is_file() and (tmp_path / "loops_pr.csv").is_file()
