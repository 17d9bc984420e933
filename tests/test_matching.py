"""The feature matcher on real indoor frames (TUM RGB-D fr3/long_office_household, ~1 s apart)."""

from __future__ import annotations

import itertools
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from _images import read_rgb

from app.config import MatchingConfig
from app.matching import FeatureMatcher, ImageFeatures, MatchingError
from hal.types import UInt8Image

TUM = "tum-fr3-long-office"


def load_tum(shared_data: Path) -> tuple[list[float], list[UInt8Image]]:
    files = sorted((shared_data / TUM).glob("*.png"))
    assert len(files) == 17, f"expected the 17 TUM frames in {shared_data / TUM}"
    images = [read_rgb(f) for f in files]
    return [float(f.stem) for f in files], images


@pytest.fixture(scope="module")
def tum(shared_data: Path) -> tuple[list[float], list[UInt8Image], list[ImageFeatures]]:
    times, images = load_tum(shared_data)
    matcher = FeatureMatcher()
    return times, images, [matcher.describe(i) for i in images]


def spearman(a: list[float], b: list[float]) -> float:
    """Spearman's rank correlation with average ranks for ties."""

    def ranks(x: list[float]) -> np.ndarray:
        arr = np.asarray(x, dtype=np.float64)
        order = arr.argsort(kind="stable")
        r = np.empty(len(arr))
        r[order] = np.arange(len(arr), dtype=np.float64)
        for value in np.unique(arr):
            tied = arr == value
            r[tied] = r[tied].mean()
        return r

    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def test_score_of_frame_0_falls_as_the_gap_grows(
    tum: tuple[list[float], list[UInt8Image], list[ImageFeatures]],
) -> None:
    times, _, feats = tum
    matcher = FeatureMatcher()
    scores = [matcher.match(feats[0], feats[k]).m_s for k in range(1, 17)]
    gaps = [times[k] - times[0] for k in range(1, 17)]
    # Measured: 0.593 0.424 0.118 0.032 0.027 0.015 0.013 for gaps of 1..7 s, then 0 from 8 s on.
    assert spearman(gaps, scores) < -0.85
    assert scores[0] > 0.4 and scores[0] - scores[-1] > 0.4
    assert all(later <= earlier + 0.01 for earlier, later in itertools.pairwise(scores))
    assert max(scores[6:]) < 0.02  # 7 s and more apart: nothing left in common


def test_m_s_counts_verified_matches_over_query_keypoints(
    tum: tuple[list[float], list[UInt8Image], list[ImageFeatures]],
) -> None:
    _, _, feats = tum
    matcher = FeatureMatcher()
    result = matcher.match(feats[1], feats[0])
    assert result.keypoints_query == feats[1].count > 400
    assert result.m_s == pytest.approx(result.inliers / feats[1].count)
    assert result.homography is not None and result.offsets_x.shape == (result.inliers,)
    assert np.all(np.abs(result.offsets_x) <= 1.0)
    same = matcher.match(feats[0], feats[0])
    assert same.m_s > 0.95 and same.scale_ratio == pytest.approx(1.0) and same.target_x == pytest.approx(0.0)


def test_matching_is_deterministic(tum: tuple[list[float], list[UInt8Image], list[ImageFeatures]]) -> None:
    _, images, feats = tum
    again = FeatureMatcher()
    f3 = again.describe(images[3])
    assert f3.descriptors is not None and feats[3].descriptors is not None
    assert np.array_equal(f3.points, feats[3].points) and np.array_equal(f3.descriptors, feats[3].descriptors)
    a, b = FeatureMatcher().match(feats[3], feats[0]), again.match(f3, feats[0])
    assert (a.m_s, a.inliers, a.scale_ratio, a.target_x) == (b.m_s, b.inliers, b.scale_ratio, b.target_x)


def test_transit_set_gives_best_image_and_progress(
    tum: tuple[list[float], list[UInt8Image], list[ImageFeatures]],
) -> None:
    _, _, feats = tum
    matcher = FeatureMatcher()
    transit_set = feats[4:13:2]  # frames 4, 6, 8, 10, 12 in approach order
    at_8 = matcher.match_set(feats[8], transit_set)
    assert at_8.best_index == 2 and at_8.progress == 0.5 and len(at_8.scores) == 5
    assert at_8.m_s == at_8.scores[2] == at_8.best.m_s
    near_11 = matcher.match_set(feats[11], transit_set)
    assert near_11.best_index in (3, 4) and near_11.progress >= 0.75
    with pytest.raises(MatchingError, match="empty"):
        matcher.match_set(feats[0], [])


def _crop(image: UInt8Image, x0: int, y0: int, w: int, h: int) -> UInt8Image:
    return np.ascontiguousarray(image[y0 : y0 + h, x0 : x0 + w])


def test_target_x_and_scale_ratio_follow_the_camera(
    tum: tuple[list[float], list[UInt8Image], list[ImageFeatures]],
) -> None:
    _, images, _ = tum
    matcher = FeatureMatcher()
    img = images[0]
    ref = matcher.describe(_crop(img, 40, 30, 560, 420))
    # Looking further right than the reference: its centre lies left of ours (target_x < 0).
    right = matcher.match(matcher.describe(_crop(img, 80, 30, 560, 420)), ref)
    left = matcher.match(matcher.describe(_crop(img, 0, 30, 560, 420)), ref)
    assert right.target_x == pytest.approx(-40 / 280, abs=0.02)
    assert left.target_x == pytest.approx(40 / 280, abs=0.02)
    # Closer than the reference (the same centre, zoomed in 1.25x): scale ratio 1.25; farther: < 1.
    closer = matcher.match(matcher.describe(_crop(img, 96, 72, 448, 336)), ref)
    assert closer.scale_ratio == pytest.approx(1.25, abs=0.05) and abs(closer.target_x) < 0.02
    farther = matcher.match(ref, matcher.describe(_crop(img, 96, 72, 448, 336)))
    assert farther.scale_ratio == pytest.approx(0.8, abs=0.04)


def test_sift_is_selectable(tum: tuple[list[float], list[UInt8Image], list[ImageFeatures]]) -> None:
    _, images, _ = tum
    sift = FeatureMatcher(replace(MatchingConfig(), detector="sift"))
    f0, f1, f5 = (sift.describe(images[k]) for k in (0, 1, 5))
    assert f0.descriptors is not None and f0.descriptors.shape[1] == 128
    assert sift.match(f1, f0).m_s > sift.match(f5, f0).m_s
    with pytest.raises(MatchingError, match="describe them again"):
        FeatureMatcher().match(f1, f0)  # an ORB matcher refuses SIFT features


def test_textureless_and_bad_images() -> None:
    matcher = FeatureMatcher()
    blank = matcher.describe(np.full((480, 640, 3), 128, np.uint8))
    assert blank.count == 0 and blank.descriptors is None
    noise = matcher.describe(np.random.default_rng(0).integers(0, 255, (240, 320), dtype=np.uint8))
    result = matcher.match(blank, noise)
    assert result.m_s == 0.0 and result.homography is None and np.isnan(result.target_x)
    assert matcher.match(noise, blank).m_s == 0.0
    with pytest.raises(MatchingError, match="uint8"):
        matcher.describe(np.zeros((240, 320, 4), np.uint8))
    with pytest.raises(MatchingError, match="uint8"):
        matcher.describe(np.zeros((240, 320, 3), np.float32))


def test_orb_pair_costs_a_few_milliseconds(
    tum: tuple[list[float], list[UInt8Image], list[ImageFeatures]],
) -> None:
    _, images, feats = tum
    matcher = FeatureMatcher()
    matcher.match(matcher.describe(images[1]), feats[0])
    t0 = time.perf_counter()
    for _ in range(10):
        matcher.match(matcher.describe(images[1]), feats[0])
    per_pair = (time.perf_counter() - t0) / 10
    # ~5.5 ms here (3.5 describe incl. resize, 2 match) with the other core busy; generous bound.
    assert per_pair < 0.03
