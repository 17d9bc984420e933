"""Feature matching and the paper's matching score m_s (eq. 2).

Every image, map or query, is converted to grey and resized to one working size
(``matching.width`` x ``matching.height``, 320 x 240 by default) before keypoints are detected:
scores and keypoint scales are only comparable between images described alike, and 320 x 240 is
where ORB-500 costs a few milliseconds per pair on the robot's Celeron. Map images are described
once, when the map is loaded (``describe`` -> ``ImageFeatures``); each query frame once per tick.

``match(query, ref)``:

1. ORB (default) or SIFT keypoints and descriptors, ``matching.features`` per image;
2. brute-force k=2 nearest neighbours query -> ref (Hamming for ORB, L2 for SIFT), Lowe's ratio
   test (``matching.ratio``), then one-to-one: of several query keypoints matched to the same
   ref keypoint only the closest is kept (a repeated texture cannot count many times);
3. geometric verification: RANSAC homography (``matching.ransac_px``); only its inliers count;
4. m_s = verified matches / keypoints detected in the query image (paper eq. (2)).

OpenCV's RANSAC seeds its own generator per call, so results are deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from app.config import MatchingConfig
from hal.types import FloatArray

__all__ = ["FeatureMatcher", "ImageFeatures", "MatchResult", "MatchingError", "SetMatch"]

_SCALE_PAIRS = 400  # keypoint pairs sampled for the scale ratio: plenty for a median
_MIN_PAIR_PX = 8.0  # pairs closer than this in the reference are too short to measure a scale


class MatchingError(ValueError):
    """An image or a feature set the matcher cannot use (wrong shape, other detector or size)."""


@dataclass(frozen=True, slots=True)
class ImageFeatures:
    """Keypoints and descriptors of one image at the working size.

    ``points`` is (n, 2) float64 pixel x, y; ``sizes`` (n,) keypoint diameters in pixels;
    ``descriptors`` (n, 32) uint8 for ORB or (n, 128) float32 for SIFT, None when n == 0.
    """

    points: FloatArray
    sizes: FloatArray
    descriptors: npt.NDArray[Any] | None
    width: int
    height: int
    detector: str

    @property
    def count(self) -> int:
        """Keypoints detected: the denominator of m_s when this image is the query."""
        return int(self.points.shape[0])


NO_MATCH_POINTS: FloatArray = np.zeros((0, 2), dtype=np.float64)
NO_MATCH_POINTS.flags.writeable = False


@dataclass(frozen=True, slots=True)
class MatchResult:
    """One query matched against one reference image.

    ``offsets_x`` are the verified query keypoints' horizontal offsets from the image centre,
    normalised to [-1, 1] (right positive). ``target_x`` is where the reference view's centre lies
    in the query image, same units: the median over verified matches of
    ``(x_q - cx) - scale_ratio * (x_r - cx)`` (a similarity model, robust where a homography of a
    3-D scene is not), NaN without matches. ``scale_ratio`` is the median ratio of distances
    between pairs of verified keypoints, query over reference: < 1 while the query camera is
    farther from the scene than the reference was, ~1 at its distance, NaN below 3 matches.
    """

    m_s: float  # paper's matching score: verified matches / keypoints in the query
    inliers: int
    keypoints_query: int
    offsets_x: FloatArray
    target_x: float
    scale_ratio: float
    homography: FloatArray | None  # query -> reference pixels, None when not verified
    # the verified pairs themselves (pixels at the working size): goal homing solves a pose from them
    query_points: FloatArray = field(default_factory=lambda: NO_MATCH_POINTS)
    ref_points: FloatArray = field(default_factory=lambda: NO_MATCH_POINTS)

    @property
    def matched(self) -> bool:
        return self.inliers > 0


@dataclass(frozen=True, slots=True)
class SetMatch:
    """A query matched against every image of a transit set (approach order)."""

    best_index: int
    m_s: float  # the best image's score
    progress: float  # best_index / (len - 1): 0 at the set's first image, 1 at its last
    scores: tuple[float, ...]  # m_s per image of the set
    best: MatchResult


NO_MATCH_OFFSETS: FloatArray = np.zeros(0, dtype=np.float64)
NO_MATCH_OFFSETS.flags.writeable = False


class FeatureMatcher:
    """ORB or SIFT matcher with ratio test, one-to-one matches and RANSAC verification."""

    def __init__(self, cfg: MatchingConfig | None = None) -> None:
        self.cfg = cfg or MatchingConfig()
        if self.cfg.detector == "orb":
            self._detector: Any = cv2.ORB.create(nfeatures=self.cfg.features)
            self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        elif self.cfg.detector == "sift":
            self._detector = cv2.SIFT.create(nfeatures=self.cfg.features)
            self._matcher = cv2.BFMatcher(cv2.NORM_L2)
        else:
            raise MatchingError(f"matching.detector = {self.cfg.detector!r} is not one of orb, sift")
        self.size = (self.cfg.width, self.cfg.height)

    # -- describe

    def describe(self, image: npt.NDArray[np.uint8]) -> ImageFeatures:
        """Keypoints and descriptors of an HxWx3 RGB or HxW grey uint8 image, at the working size."""
        grey = self._grey(image)
        keypoints, descriptors = self._detector.detectAndCompute(grey, None)
        n = len(keypoints)
        points = np.array([k.pt for k in keypoints], dtype=np.float64).reshape(n, 2)
        sizes = np.array([k.size for k in keypoints], dtype=np.float64).reshape(n)
        if descriptors is None or n == 0:
            descriptors = None
        return ImageFeatures(points, sizes, descriptors, self.size[0], self.size[1], self.cfg.detector)

    def _grey(self, image: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
            raise MatchingError(
                f"expected an HxWx3 RGB or HxW grey uint8 image, got {image.dtype} {image.shape}"
            )
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        if (grey.shape[1], grey.shape[0]) != self.size:
            # INTER_AREA averages: a downscaled image keeps the corners ORB needs instead of aliasing
            grey = cv2.resize(grey, self.size, interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(grey)

    # -- match

    def match(self, query: ImageFeatures, ref: ImageFeatures) -> MatchResult:
        """Verified matches of ``query`` against ``ref`` and the score m_s."""
        self._check(query)
        self._check(ref)
        n_query = query.count
        pairs = self._ratio_matches(query, ref)
        if pairs.shape[0] < self.cfg.min_matches:
            return _no_match(n_query)
        q = query.points[pairs[:, 0]]
        r = ref.points[pairs[:, 1]]
        homography, mask = cv2.findHomography(
            q.astype(np.float32), r.astype(np.float32), cv2.RANSAC, self.cfg.ransac_px
        )
        if homography is None or mask is None:
            return _no_match(n_query)
        keep = mask.ravel().astype(bool)
        q, r = q[keep], r[keep]
        inliers = int(keep.sum())
        if inliers == 0:
            return _no_match(n_query)
        m_s = inliers / n_query  # paper eq. (2): verified matches / keypoints detected in the query
        cx = half_w = 0.5 * query.width
        scale = _scale_ratio(q, r)
        s = 1.0 if math.isnan(scale) else scale
        # where the reference's centre lies in the query, under x_q - cx = s (x_r - cx) + t
        target = float(np.median((q[:, 0] - cx) - s * (r[:, 0] - cx))) / half_w
        return MatchResult(
            m_s=float(m_s),
            inliers=inliers,
            keypoints_query=n_query,
            offsets_x=(q[:, 0] - cx) / half_w,
            target_x=target,
            scale_ratio=scale,
            homography=np.asarray(homography, dtype=np.float64),
            query_points=q,
            ref_points=r,
        )

    def match_set(self, query: ImageFeatures, transit_set: list[ImageFeatures]) -> SetMatch:
        """``query`` against every image of ``transit_set``; the best one (first on ties) wins."""
        if not transit_set:
            raise MatchingError("the transit set is empty")
        results = [self.match(query, ref) for ref in transit_set]
        scores = tuple(res.m_s for res in results)
        best = int(np.argmax(scores))
        progress = best / (len(transit_set) - 1) if len(transit_set) > 1 else 1.0
        return SetMatch(best, scores[best], progress, scores, results[best])

    def ratio_pairs(self, query: ImageFeatures, ref: ImageFeatures) -> tuple[FloatArray, FloatArray]:
        """Query and reference pixels of the ratio-test matches, before any geometric model
        (goal homing verifies them with its own 3-D model, which a homography would cut short)."""
        self._check(query)
        self._check(ref)
        pairs = self._ratio_matches(query, ref)
        return query.points[pairs[:, 0]], ref.points[pairs[:, 1]]

    def _check(self, features: ImageFeatures) -> None:
        if features.detector != self.cfg.detector or (features.width, features.height) != self.size:
            raise MatchingError(
                f"features from {features.detector} at {features.width}x{features.height}, but this "
                f"matcher uses {self.cfg.detector} at {self.size[0]}x{self.size[1]}: describe them again"
            )

    def _ratio_matches(self, query: ImageFeatures, ref: ImageFeatures) -> npt.NDArray[np.intp]:
        """(k, 2) query/ref index pairs passing the ratio test, one per ref keypoint."""
        if query.descriptors is None or ref.descriptors is None or ref.count < 2:
            return np.zeros((0, 2), dtype=np.intp)
        best: dict[int, tuple[float, int]] = {}
        ratio = self.cfg.ratio
        for candidates in self._matcher.knnMatch(query.descriptors, ref.descriptors, k=2):
            if len(candidates) < 2:
                continue
            first, second = candidates
            if first.distance >= ratio * second.distance:
                continue
            seen = best.get(first.trainIdx)
            if seen is None or first.distance < seen[0]:
                best[first.trainIdx] = (first.distance, first.queryIdx)
        rows = sorted((qi, ti) for ti, (_, qi) in best.items())  # query order: deterministic input to RANSAC
        return np.array(rows, dtype=np.intp).reshape(len(rows), 2)


def _no_match(n_query: int) -> MatchResult:
    return MatchResult(0.0, 0, n_query, NO_MATCH_OFFSETS, math.nan, math.nan, None)


def _scale_ratio(q: FloatArray, r: FloatArray) -> float:
    """Median of |q_i - q_j| / |r_i - r_j| over keypoint pairs (a fixed, deterministic sample)."""
    n = q.shape[0]
    if n < 3:
        return math.nan
    if n * (n - 1) // 2 <= _SCALE_PAIRS:
        i, j = np.triu_indices(n, k=1)
    else:
        # Pairs (i, i + k): spread over the whole set without a random generator.
        idx = np.arange(_SCALE_PAIRS)
        i = idx % n
        j = (i + 1 + (idx * 7919) % (n - 1)) % n
    dr = np.hypot(*(r[i] - r[j]).T)
    dq = np.hypot(*(q[i] - q[j]).T)
    ok = dr >= _MIN_PAIR_PX
    if not ok.any():
        return math.nan
    return float(np.median(dq[ok] / dr[ok]))
