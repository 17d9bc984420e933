"""The likelihood field sensor model (Probabilistic Robotics 6.4; AMCL's ``likelihood_field``).

A beam's endpoint, projected from a particle's pose, is scored by the distance ``d`` to the
nearest occupied cell of the map:

    p(z_k | x, m) = z_hit * exp(-d^2 / (2 sigma_hit^2)) + z_rand / z_max

(AMCL's form: the Gaussian is not normalised, so ``z_hit`` and ``z_rand`` weigh the two parts
directly). Beams at or beyond ``z_max`` and those without an echo are skipped, as AMCL skips
max-range readings. The beams of one scan are not independent (neighbours see the same wall), so
the product over beams is tempered: ``log w = gamma * sum_k log p(z_k)`` with ``gamma`` < 1, the
usual remedy for an over-confident filter (Probabilistic Robotics 6.3.4); AMCL's own remedy is
its ad-hoc ``1 + sum p^3``.

The per-cell term is tabulated once from the map's distance field, so scoring N particles times
K beams is one gather.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from app.baseline.occupancy import OccupancyMap
from hal.types import Scan

__all__ = ["BeamSet", "LikelihoodConfig", "LikelihoodField", "select_beams"]

NO_ECHO_M: Final = 0.01  # S300: 0 = no measurement


@dataclass(frozen=True, slots=True)
class LikelihoodConfig:
    """Sensor model constants (AMCL's parameter names in brackets)."""

    z_hit: float = 0.5  # weight of the Gaussian around the map's obstacles [z_hit]
    z_rand: float = 0.5  # weight of the uniform part: unmapped obstacles, people [z_rand]
    sigma_hit_m: float = 0.1  # [sigma_hit]
    z_max_m: float = 30.0  # the scanner's range; readings at or beyond it are skipped [laser_max_range]
    max_beams: int = 60  # beams used per update, evenly spaced over the 541 [max_beams]
    gamma: float = 0.2  # temper: log w = gamma * sum log p (the beams are correlated)


@dataclass(frozen=True, slots=True)
class BeamSet:
    """The beams of one scan the model uses, in the robot (axle) frame: the scanner's origin and
    each beam's endpoint offset."""

    angles: npt.NDArray[np.float64]
    ranges: npt.NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.ranges.shape[0])


def select_beams(scan: Scan, cfg: LikelihoodConfig) -> BeamSet:
    """``max_beams`` beams evenly spaced over the scan (AMCL's step), without the no-echo and
    max-range ones."""
    n = scan.ranges.shape[0]
    k = max(2, min(cfg.max_beams, n))
    idx = np.unique(np.round(np.linspace(0, n - 1, k)).astype(np.int64))
    r, a = scan.ranges[idx], scan.angles[idx]
    ok = np.isfinite(r) & (r > NO_ECHO_M) & (r < cfg.z_max_m)
    return BeamSet(np.asarray(a[ok], dtype=np.float64), np.asarray(r[ok], dtype=np.float64))


class LikelihoodField:
    """``log p(z_k | x, m)`` per map cell, and the tempered log-likelihood of a scan for particles."""

    def __init__(self, occupancy: OccupancyMap, cfg: LikelihoodConfig, scanner_x_m: float) -> None:
        self.map = occupancy
        self.cfg = cfg
        self.scanner_x = scanner_x_m
        d = occupancy.distance
        p = cfg.z_hit * np.exp(-(d * d) / (2.0 * cfg.sigma_hit_m**2)) + cfg.z_rand / cfg.z_max_m
        self.log_p: npt.NDArray[np.float64] = np.log(p)
        # an endpoint off the grid is as far from everything as the field goes
        self.log_p_far = math.log(
            cfg.z_hit * math.exp(-float(d.max()) ** 2 / (2.0 * cfg.sigma_hit_m**2)) + cfg.z_rand / cfg.z_max_m
        )

    def endpoints(
        self, x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], yaw: npt.NDArray[np.float64],
        beams: BeamSet,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Map-frame endpoints, (particles, beams), of ``beams`` seen from axle poses ``x, y, yaw``."""
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        lx = self.scanner_x + beams.ranges * np.cos(beams.angles)  # robot frame, x ahead
        ly = beams.ranges * np.sin(beams.angles)
        ex = x[:, None] + c * lx[None, :] - s * ly[None, :]
        ey = y[:, None] + s * lx[None, :] + c * ly[None, :]
        return ex, ey

    def beam_log_p(
        self, x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], yaw: npt.NDArray[np.float64],
        beams: BeamSet,
    ) -> npt.NDArray[np.float64]:
        """``log p(z_k | x, m)`` for every particle and beam, (particles, beams)."""
        ex, ey = self.endpoints(x, y, yaw, beams)
        return self.map.lookup(self.log_p, ex, ey, self.log_p_far)

    def log_likelihood(
        self, x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], yaw: npt.NDArray[np.float64],
        beams: BeamSet,
    ) -> npt.NDArray[np.float64]:
        """The tempered ``gamma * sum_k log p(z_k | x, m)`` per particle."""
        if len(beams) == 0:
            return np.zeros(x.shape[0])
        out: npt.NDArray[np.float64] = self.cfg.gamma * self.beam_log_p(x, y, yaw, beams).sum(axis=1)
        return out

    def fit(self, x: float, y: float, yaw: float, beams: BeamSet, within_m: float = 0.1) -> float:
        """How well a scan fits the map from one pose: the share of beams whose endpoint lies within
        ``within_m`` of a mapped obstacle (1.0 in the unchanged scene at the true pose)."""
        if len(beams) == 0:
            return math.nan
        ex, ey = self.endpoints(np.array([x]), np.array([y]), np.array([yaw]), beams)
        d = self.map.lookup(self.map.distance, ex, ey, math.inf)
        return float((d <= within_m).mean())
