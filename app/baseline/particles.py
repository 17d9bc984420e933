"""Monte Carlo localisation: a particle filter on the likelihood field (AMCL without KLD).

The filter tracks the robot's axle pose in the map frame with ``N`` particles (fixed N, all
arrays: one update is a handful of numpy operations on N x beams):

* **Motion**: the odometry motion model (Probabilistic Robotics table 5.6, AMCL's ``diff``
  model): the odometry step between two updates is split into rot1, trans, rot2, and each
  particle gets its own noisy copy with standard deviations from ``alpha1..alpha4``.
* **Sensor**: ``LikelihoodField.log_likelihood`` of the subsampled scan; particles whose centre is
  not on a free cell (in a wall, outside the building) get no weight: a robot cannot stand there.
* **Resampling**: low-variance (systematic) resampling when the effective sample size falls
  below ``resample_neff`` * N (Probabilistic Robotics 4.3.4: fewer resamplings, less depletion).
* **Estimate**: the weighted mean (circular for yaw) and its spread.

``Localiser`` wraps it the way AMCL runs it: the filter is updated only once the odometry has
moved ``update_min_d`` or turned ``update_min_a`` since the last update (plus once right after the
initial pose is given), and between updates the estimate is the last one carried along by the
odometry (AMCL's map -> odom transform).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.baseline.likelihood import BeamSet, LikelihoodConfig, LikelihoodField, select_beams
from app.baseline.occupancy import OccupancyMap
from app.odometry import OdomPose, wrap
from hal.sim.geometry import Pose2D
from hal.types import Scan

__all__ = ["FilterConfig", "Localiser", "ParticleFilter", "PoseEstimate", "low_variance_resample"]

Floats = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class FilterConfig:
    """Particle filter constants (AMCL's parameter names in brackets)."""

    particles: int = 1000  # N, fixed [min_particles = max_particles]
    alpha1: float = 0.1  # rotation noise from rotation [alpha1]
    alpha2: float = 0.1  # rotation noise from translation [alpha2]
    alpha3: float = 0.1  # translation noise from translation [alpha3]
    alpha4: float = 0.1  # translation noise from rotation [alpha4]
    update_min_d: float = 0.1  # m moved before the next filter update [update_min_d]
    update_min_a: float = 0.15  # rad turned before the next filter update [update_min_a]
    resample_neff: float = 0.5  # resample when N_eff < this * N
    # the spread of the particles around an initial pose: the covariance RViz's "2D Pose Estimate"
    # sends with it (0.25 m^2, 0.0685 rad^2)
    initial_sigma_xy_m: float = 0.5
    initial_sigma_yaw_rad: float = math.sqrt(0.0685)


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """The filter's pose (map frame) and the particles' spread around it."""

    x: float
    y: float
    yaw: float
    sigma_xy_m: float  # sqrt of the mean of the x and y variances
    sigma_yaw_rad: float

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.yaw)


def low_variance_resample(weights: Floats, rng: np.random.Generator) -> npt.NDArray[np.int64]:
    """Indices of N particles drawn by systematic resampling (one random offset, N equal steps;
    Probabilistic Robotics table 4.4): low variance, and O(N)."""
    n = weights.shape[0]
    cum = np.cumsum(weights)
    cum[-1] = 1.0  # round-off must not leave the last step beyond the end
    steps = (rng.uniform(0.0, 1.0 / n) + np.arange(n) / n).astype(np.float64)
    out: npt.NDArray[np.int64] = np.searchsorted(cum, steps, side="left").astype(np.int64)
    return out


class ParticleFilter:
    """Particles ``x, y, yaw`` with normalised ``weights``; see the module docstring."""

    def __init__(self, field: LikelihoodField, cfg: FilterConfig, rng: np.random.Generator) -> None:
        self.field = field
        self.cfg = cfg
        self.rng = rng
        n = cfg.particles
        self.x: Floats = np.zeros(n)
        self.y: Floats = np.zeros(n)
        self.yaw: Floats = np.zeros(n)
        self.weights: Floats = np.full(n, 1.0 / n)
        self.resamplings = 0

    def initialise(self, pose: Pose2D, sigma_xy: float, sigma_yaw: float) -> None:
        """Particles drawn around a given pose (an operator's initial pose estimate)."""
        n = self.cfg.particles
        self.x = pose.x + self.rng.normal(0.0, sigma_xy, n)
        self.y = pose.y + self.rng.normal(0.0, sigma_xy, n)
        self.yaw = pose.yaw + self.rng.normal(0.0, sigma_yaw, n)
        self.weights = np.full(n, 1.0 / n)

    def predict(self, before: OdomPose, after: OdomPose) -> None:
        """Odometry motion model: move every particle by its own noisy copy of the odometry step."""
        c = self.cfg
        dx, dy = after.x - before.x, after.y - before.y
        trans = math.hypot(dx, dy)
        # an in-place turn has no direction of travel: rot1 would be noise (AMCL does the same)
        rot1 = wrap(math.atan2(dy, dx) - before.yaw) if trans >= 0.01 else 0.0
        rot2 = wrap(after.yaw - before.yaw - rot1)
        # driving backwards is a small rotation, not a half turn, for the noise (AMCL)
        rot1_n = min(abs(rot1), abs(wrap(rot1 - math.pi)))
        rot2_n = min(abs(rot2), abs(wrap(rot2 - math.pi)))
        n = self.x.shape[0]
        sd_rot1 = math.sqrt(c.alpha1 * rot1_n**2 + c.alpha2 * trans**2)
        sd_trans = math.sqrt(c.alpha3 * trans**2 + c.alpha4 * (rot1_n**2 + rot2_n**2))
        sd_rot2 = math.sqrt(c.alpha1 * rot2_n**2 + c.alpha2 * trans**2)
        r1 = rot1 - self.rng.normal(0.0, sd_rot1, n) if sd_rot1 > 0 else np.full(n, rot1)
        tr = trans - self.rng.normal(0.0, sd_trans, n) if sd_trans > 0 else np.full(n, trans)
        r2 = rot2 - self.rng.normal(0.0, sd_rot2, n) if sd_rot2 > 0 else np.full(n, rot2)
        heading = self.yaw + r1
        self.x = self.x + tr * np.cos(heading)
        self.y = self.y + tr * np.sin(heading)
        self.yaw = heading + r2

    def correct(self, beams: BeamSet) -> None:
        """Weight by the scan's likelihood; resample when the weights have degenerated."""
        if len(beams) == 0:
            return
        log_w = np.log(np.maximum(self.weights, 1e-300)) + self.field.log_likelihood(
            self.x, self.y, self.yaw, beams
        )
        log_w = np.where(self.field.map.free(self.x, self.y), log_w, -np.inf)
        top = float(log_w.max())
        if not math.isfinite(top):
            return  # every particle in a wall: the weights carry no information, keep the old ones
        w = np.exp(log_w - top)
        self.weights = w / w.sum()
        if self.effective_size() < self.cfg.resample_neff * self.cfg.particles:
            self.resample()

    def effective_size(self) -> float:
        """N_eff = 1 / sum w^2."""
        return float(1.0 / np.sum(self.weights**2))

    def resample(self) -> None:
        idx = low_variance_resample(self.weights, self.rng)
        self.x, self.y, self.yaw = self.x[idx], self.y[idx], self.yaw[idx]
        self.weights = np.full(idx.shape[0], 1.0 / idx.shape[0])
        self.resamplings += 1

    def estimate(self) -> PoseEstimate:
        w = self.weights
        mx, my = float(np.dot(w, self.x)), float(np.dot(w, self.y))
        s, c = float(np.dot(w, np.sin(self.yaw))), float(np.dot(w, np.cos(self.yaw)))
        yaw = math.atan2(s, c)
        var_xy = 0.5 * float(np.dot(w, (self.x - mx) ** 2) + np.dot(w, (self.y - my) ** 2))
        # circular spread: sqrt(-2 ln R), R the mean resultant length
        r = min(max(math.hypot(s, c), 1e-12), 1.0)
        return PoseEstimate(mx, my, yaw, math.sqrt(var_xy), math.sqrt(-2.0 * math.log(r)))


def _compose(base: Pose2D, before: OdomPose, after: OdomPose) -> Pose2D:
    """``base`` moved by the odometry step before -> after, taken in the robot's own frame."""
    lx, ly = before.to_robot(after.x, after.y)
    dyaw = after.yaw - before.yaw
    x, y = base.transform(lx, ly)
    return Pose2D(x, y, wrap(base.yaw + dyaw))


class Localiser:
    """AMCL's loop around the filter: update on enough motion, carry the estimate by odometry."""

    def __init__(
        self,
        occupancy: OccupancyMap,
        *,
        scanner_x_m: float,
        filter_cfg: FilterConfig | None = None,
        likelihood_cfg: LikelihoodConfig | None = None,
        seed: int = 0,
    ) -> None:
        self.cfg = filter_cfg or FilterConfig()
        self.field = LikelihoodField(occupancy, likelihood_cfg or LikelihoodConfig(), scanner_x_m)
        self.filter = ParticleFilter(self.field, self.cfg, np.random.default_rng(seed))
        self._odom_at_update: OdomPose | None = None
        self._estimate: PoseEstimate | None = None
        self._force = False
        self._last_scan = -1
        self.updates = 0

    def set_initial_pose(self, pose: Pose2D, odom: OdomPose) -> None:
        """The operator's pose estimate (Nav2's "2D Pose Estimate"): particles around it, and a
        filter update at the next scan whether or not the robot moved (AMCL does the same)."""
        self.filter.initialise(pose, self.cfg.initial_sigma_xy_m, self.cfg.initial_sigma_yaw_rad)
        self._odom_at_update = odom
        self._estimate = self.filter.estimate()
        self._force = True

    def update(self, odom: OdomPose, scan: Scan | None) -> Pose2D:
        """The map pose now, after a filter update when the robot has moved enough and a fresh scan
        is there."""
        if self._odom_at_update is None or self._estimate is None:
            raise RuntimeError("set_initial_pose first")
        ref = self._odom_at_update
        moved = math.hypot(odom.x - ref.x, odom.y - ref.y)
        turned = abs(odom.yaw - ref.yaw)
        fresh = scan is not None and scan.scan_number != self._last_scan
        due = self._force or moved >= self.cfg.update_min_d or turned >= self.cfg.update_min_a
        if due and fresh and scan is not None:
            self.filter.predict(ref, odom)
            self.filter.correct(select_beams(scan, self.field.cfg))
            self._estimate = self.filter.estimate()
            self._odom_at_update = odom
            self._last_scan = scan.scan_number
            self._force = False
            self.updates += 1
        return _compose(self._estimate.pose, self._odom_at_update, odom)

    @property
    def estimate(self) -> PoseEstimate | None:
        """The filter's estimate at its last update (not carried by odometry since)."""
        return self._estimate
