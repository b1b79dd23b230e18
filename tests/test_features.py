"""ORB extraction: OpenCV's detector with grid bucketing, and ORB-SLAM's extractor."""

import cv2
import numpy as np
import pytest

from slam.features import FeatureConfig, OrbExtractor, _ic_angle


def _two_contrast_image(seed: int = 0) -> np.ndarray:
    """(480, 640) uint8: strong random squares on the left half, the same pattern at 1/8 of the
    contrast on the right (corners there score below 20 but above 7)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((480, 640), np.float32)
    for _ in range(900):
        x, y, s = rng.integers(0, 640), rng.integers(0, 480), rng.integers(3, 12)
        img[y:y + s, x:x + s] = rng.uniform(0, 1)
    img = cv2.GaussianBlur(img, (3, 3), 0.7)
    out = 128 + (img - 0.5) * np.where(np.arange(640) < 320, 200.0, 25.0)[None, :]
    return np.clip(out, 0, 255).astype(np.uint8)


def test_orbslam_extractor_fills_low_contrast_cells_and_splits_levels():
    img = _two_contrast_image()
    kp_cv, desc_cv = OrbExtractor(FeatureConfig(n_features=1000, extractor="opencv")).detect(img)
    kp_os, desc_os = OrbExtractor(FeatureConfig(n_features=1000, extractor="orbslam")).detect(img)
    assert 0 < len(kp_os) <= 1000 and desc_os.shape == (len(kp_os), 32)
    right = lambda kps: sum(k.pt[0] > 340 for k in kps)
    # The lower FAST threshold finds the faint half; OpenCV's single threshold (12) hardly does.
    assert right(kp_os) > 0.25 * len(kp_os)
    assert right(kp_os) > 3 * max(right(kp_cv), 1)
    # Each level's share decreases with its area, as ORB-SLAM's mnFeaturesPerLevel.
    per_level = np.bincount([k.octave for k in kp_os], minlength=8)
    assert per_level[0] > per_level[3] > per_level[7] > 0
    # Keypoints are in level-0 pixels, inside the image.
    uv = np.array([k.pt for k in kp_os])
    assert uv.min() >= 0 and (uv[:, 0] < 640).all() and (uv[:, 1] < 480).all()


def test_intensity_centroid_angle_matches_opencv_orb():
    img = _two_contrast_image(1)
    orb = cv2.ORB_create(2000, 1.2, 1, 19, 0, 2, cv2.ORB_HARRIS_SCORE, 31, 20)
    kps = orb.detect(img, None)
    pts = np.array([k.pt for k in kps], np.float32)
    ref = np.array([k.angle for k in kps])
    diff = np.abs((_ic_angle(img, pts) - ref + 180.0) % 360.0 - 180.0)
    assert len(kps) > 200
    assert np.median(diff) < 2.0 and np.percentile(diff, 90) < 15.0


@pytest.mark.parametrize("method", ["opencv", "orbslam"])
def test_descriptors_match_across_an_in_plane_rotation(method):
    """The orientation makes the descriptors rotation invariant: matches between an image and its
    90-degree rotation land where the rotation puts them."""
    img = _two_contrast_image(2)[:, :320]  # the strong half: both extractors find corners there
    rot = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)
    ex = OrbExtractor(FeatureConfig(n_features=500, extractor=method))
    k1, d1 = ex.detect(img)
    k2, d2 = ex.detect(rot)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    h = img.shape[0]
    good = 0
    for m in matches:
        x, y = k1[m.queryIdx].pt
        u, v = k2[m.trainIdx].pt
        good += np.hypot(u - (h - 1 - y), v - x) < 3.0
    assert len(matches) > 100
    assert good > 0.6 * len(matches)


def test_orbslam_thresholds_must_decrease():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="lower <= threshold"):
        FeatureConfig(orbslam_fast_thresholds=(7, 20))
    assert FeatureConfig(orbslam_fast_thresholds=(12, 12)).orbslam_fast_thresholds == (12, 12)
