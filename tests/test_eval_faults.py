"""`roomnav eval missions --faults SPEC`: the spec is checked before anything runs, every episode
gets the faults, and the report counts what the robot did about them (app.faults.FaultWatch).

The episodes are short (a few simulated seconds, 1 episode, the base scene): the faults start 1 s
into the mission (3 s on the rig clock: the drives are enabled first), while the robot turns in
init_rotate (roomnav) or starts along its path (amcl). Lock-step and seeded: the same run every time.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from app.demo import demo_map_dir
from app.eval_missions import (
    Episode,
    EpisodeResult,
    fault_counts,
    plan_episodes,
    run_episode,
    summarise,
    table,
)
from app.faults import Fault, FaultRecord

WORLD = "warehouse-4"


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("drive_fault@30,gremlins", "unknown fault 'gremlins' (valid: drive_fault, drive_silent, "),
        ("drive_fault@soon", "fault 'drive_fault@soon': time 'soon' is not a number of seconds"),
        ("scanner_silent@2:-1", "fault 'scanner_silent@2:-1': duration '-1' must be a number >= 0 or inf"),
        (" , ", "no fault named"),
        ("", "no fault named"),  # given but empty is a mistake, not "no faults"
    ],
)
def test_eval_missions_refuses_a_bad_fault_spec_before_anything_runs(
    spec: str,
    message: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import app.eval_missions
    from app.cli import main

    def planned(*args: object, **kwargs: object) -> None:
        raise AssertionError("episodes were planned despite a bad --faults")

    monkeypatch.setattr(app.eval_missions, "plan_episodes", planned)
    out = tmp_path / "report"
    rc = main(["eval", "missions", "--episodes", "1", "--faults", spec, "--out", str(out)])
    assert rc == 2  # EXIT_USAGE, as `roomnav demo --faults`
    err = capsys.readouterr().err
    assert err.startswith("roomnav: --faults: " + message), err
    assert not out.exists()


def test_the_report_table_has_a_fault_column_only_with_faults() -> None:
    ep = Episode(WORLD, "base", 0, 0, "dock", "packing", (4.5, 3.5, 0.0), (3.0, 9.5, 0.0), 9.0)
    records = [
        FaultRecord(Fault("scanner_silent", 1.0, 1.0), started=3.0, ended=4.0, reported=3.1, faulted=True,
                    stopped=3.2, moving=6.8),
        FaultRecord(Fault("kidnap", 1.0, 0.0), started=3.0, ended=3.0, reported=7.0, stopped=3.5),  # a replan
        FaultRecord(Fault("drive_fault", 9.0, 3.0)),  # the episode ended before it was due
    ]
    result = EpisodeResult(ep, False, False, "init_rotate", "", 6.0, math.inf, 0.0, 0.0, 0, 1, 1, 1.0, 1.0,
                           faults=records, fault_states=[(3.1, "interlock fault: scanner silent")])
    assert fault_counts(records) == {
        "faults_injected": 2, "faults_reported": 2, "faults_stopped": 1, "faults_moving_again": 1,
    }
    plain = table(summarise([result]))
    assert "faults" not in plain and plain.splitlines()[1] == "|" + "---|" * 11  # unchanged without --faults
    (row,) = summarise([result], faults=True)
    assert row["fault_states"] == 1 and row["faults_injected"] == 2
    lines = table([row]).splitlines()
    assert lines[0].endswith("| faults: injected / reported / stopped for / moving again |")
    assert lines[1] == "|" + "---|" * 12
    assert lines[2].endswith("| - | 2 / 2 / 1 / 1 |")


def test_eval_missions_with_a_scanner_silence_reports_the_interlock_stop_and_the_recovery(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main

    rc = main(["eval", "missions", "--world", WORLD, "--variants", "base", "--episodes", "1", "--jobs", "1",
               "--methods", "roomnav", "--max-time", "6", "--faults", "scanner_silent@1:1",
               "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "faults injected 1, reported 1, stopped for 1, moving again 1" in out  # the episode's line
    assert "Faults in every episode (name@t:duration, " in out and "): scanner_silent@1:1\n" in out
    report = json.loads((tmp_path / f"missions-{WORLD}.json").read_text())
    assert report["faults"] == "scanner_silent@1:1"
    (row,) = report["summary"]
    assert row["interlock_stops"] == 1 and row["fault_states"] == 1
    counts = ("faults_injected", "faults_reported", "faults_stopped", "faults_moving_again")
    assert [row[k] for k in counts] == [1, 1, 1, 1]
    (episode,) = report["episodes"]
    (record,) = episode["faults"]
    assert record["fault"] == {"name": "scanner_silent", "at_s": 1.0, "duration_s": 1.0}
    assert record["started"] == pytest.approx(3.0) and record["ended"] == pytest.approx(4.0)
    assert record["report"] == "interlock fault: scanner silent"
    assert record["reported"] == pytest.approx(3.1) and record["stopped"] == pytest.approx(3.2)
    assert record["moving"] > record["ended"]  # init_rotate turns again after the navigator's hold
    md = (tmp_path / f"missions-{WORLD}.md").read_text()
    assert "--faults scanner_silent@1:1`" in md and "): scanner_silent@1:1" in md
    assert "| roomnav | base | 1 |" in md and md.count("| 1 / 1 / 1 / 1 |") == 1


def test_an_amcl_episode_takes_the_same_faults_through_the_same_drivers() -> None:
    """The baseline enters its fault state for a drive fault and for the drives dropping out under a
    stalled cycle (and drives on once they are reset); it has no state for a scanner silence: the
    interlock stops it, counted as an interlock stop only."""
    (ep,) = plan_episodes(WORLD, ["base"], 1, 0, ("amcl",))
    spec = "drive_fault@1:1,scanner_silent@4:1,perception_stall@7,camera_dropout@100"
    r = run_episode(ep, str(demo_map_dir(WORLD)), None, 12.0, spec)
    assert r.error == "" and r.episode.method == "amcl"
    drive, scanner, stall, camera = r.faults
    assert drive.faulted and drive.report.startswith("drive fault: left drive (node 1): fault: 0x2310")
    assert stall.faulted and "after EMCY 0x8250 RPDO timeout" in stall.report  # the drives' own deadline
    for rec in (drive, stall):
        assert rec.stopped is not None and rec.ended is not None and rec.moving is not None
        assert rec.started is not None and rec.started <= rec.stopped <= rec.ended < rec.moving
    assert scanner.started == pytest.approx(6.0) and scanner.reported is None
    assert camera.started is None  # due after the episode's 12 s
    assert r.interlock_stops == 3  # one for each fault injected
    assert [t for t, _ in r.fault_states] == [pytest.approx(3.1), pytest.approx(11.0)]
    assert fault_counts(r.faults) == {
        "faults_injected": 3, "faults_reported": 2, "faults_stopped": 2, "faults_moving_again": 2,
    }
