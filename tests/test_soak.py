"""The soak's verdict (pure functions on synthetic samples) and a short soak with recording (slow)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.soak import RecordingCheck, Sample, growth_verdict


def _series(rss: list[float], *, threads: int = 10, fds: int = 9,
            extra_thread_at: int | None = None, extra_fd_at: int | None = None) -> list[Sample]:
    out = []
    for i, r in enumerate(rss):
        t = threads + (1 if extra_thread_at is not None and i >= extra_thread_at else 0)
        f = fds + (1 if extra_fd_at is not None and i >= extra_fd_at else 0)
        out.append(Sample(60.0 * i, 30.0 * i, i // 3, r, 400_000 + i, 1, t, f))
    return out


def test_flat_series_passes() -> None:
    # warm-up growth in the first quarter and noise of a few MB are no leak
    rss = [600.0, 620.0, 630.0] + [640.0 + (3.0 if i % 2 else -3.0) for i in range(37)]
    v = growth_verdict(_series(rss))
    assert v.ok, v.reasons
    assert abs(v.rss_growth_mb) < 5.0
    assert v.threads == (10, 10) and v.fds == (9, 9)


def test_growing_rss_fails() -> None:
    rss = [640.0 + 1.0 * i for i in range(40)]  # 1 MB a sample: 20 MB between the quarters' medians
    v = growth_verdict(_series(rss))
    assert not v.ok
    assert "RSS grew" in v.reasons[0]


def test_bound_is_the_smaller_of_fraction_and_megabytes() -> None:
    rss = [100.0] * 20 + [106.0] * 20  # 6 MB: under 20 MB but over 5 % of 100 MB
    v = growth_verdict(_series(rss))
    assert not v.ok and v.rss_bound_mb == pytest.approx(5.0)


def test_one_more_thread_or_fd_fails() -> None:
    flat = [640.0] * 40
    assert growth_verdict(_series(flat, extra_thread_at=35)).reasons == ("threads 10 -> 11",)
    assert growth_verdict(_series(flat, extra_fd_at=39)).reasons == ("fds 9 -> 10",)
    # a thread there from the start (11 in every quarter) is no growth
    assert growth_verdict(_series(flat, extra_thread_at=0)).ok


def test_too_few_samples_fail() -> None:
    v = growth_verdict(_series([640.0] * 7))
    assert not v.ok and "only 7 samples" in v.reasons[0]


def test_recording_check_counts_per_channel() -> None:
    good = RecordingCheck(Path("x.mcap"), 1, {"/scan": 3, "/odom": 2}, {"/scan": 3, "/odom": 2}, False)
    assert good.ok
    lost = RecordingCheck(Path("x.mcap"), 1, {"/scan": 3, "/odom": 2}, {"/scan": 2, "/odom": 2}, False)
    assert not lost.ok and any("LOST" in line for line in lost.lines())
    assert not RecordingCheck(Path("x.mcap"), 1, {"/scan": 3}, {"/scan": 3}, True).ok  # cut short
    assert not RecordingCheck(Path("x.mcap"), 1, {}, {}, False).ok  # nothing written is no soak


@pytest.mark.slow
def test_short_soak_records_completely(tmp_path: Path) -> None:
    """Two missions of a soak (at most 2 min of simulated time): samples taken, every cycle timed,
    and every message written read back."""
    from app.demo import demo_config, demo_map_dir
    from app.soak import run_soak, summary

    map_dir = demo_map_dir()
    cfg = demo_config(map_dir)
    out = tmp_path / "soak.mcap"
    result = run_soak(cfg, map_dir, sim_hours=1.0, seed=1, record=out, sample_every_s=10.0,
                      mission_limit_s=60.0, max_missions=2)
    assert len(result.missions) == 2
    assert result.sim_s <= 121.0  # two missions cut at their limit (or sooner), not the hour
    assert result.cycles == len(result.cycle_ms) > 1000
    assert len(result.samples) >= 8
    assert result.verdict is not None
    assert result.recording is not None and result.recording.ok, result.recording
    written = result.recording.written
    assert written["/scan"] > 0 and written["/odom"] == result.cycles
    # frames at 2 Hz, not the camera's 10 (plus the warm-up cycle's frame)
    assert abs(written["/camera/color/compressed"] - result.sim_s * 2) <= 3
    assert "SOAK" in summary(result, cfg.service.stall_s)
