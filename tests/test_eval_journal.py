"""The episode journal of `roomnav eval missions` and ``--resume``."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import pytest

from app.eval_journal import EpisodeJournal, episode_key, files_digest, result_from_dict
from app.eval_missions import Episode, EpisodeResult
from app.faults import Fault, FaultRecord

CONDITIONS = {"map": "0123456789abcdef", "config": None, "max_time_s": 600.0, "faults": None}


def a_result(index: int = 0, success: bool = True) -> EpisodeResult:
    ep = Episode("warehouse-4", "obstacles", index, 1234 + index, "dock", "office", (1.0, 2.0, 0.5),
                 (8.0, 9.0, -1.0), 11.5, "roomnav")
    return EpisodeResult(
        ep, success, success, "goal_reached" if success else "seek_transit", "" if success else "time out",
        130.0, 0.1 if success else math.inf, 14.2, 0.8 if success else 0.0, 0, 1, 2, 55.0, math.nan,
        trajectory=[(0.0, 1.0, 2.0, "init_rotate"), (1.0, 1.1, 2.0, "classify")],
        faults=[FaultRecord(Fault("scanner_silent", 1.0, 1.0), started=3.0, ended=4.0, reported=3.1,
                            report="interlock fault: scanner silent", faulted=True, stopped=3.2)],
        fault_states=[(3.1, "interlock fault: scanner silent")],
    )


def test_a_result_comes_back_from_its_journal_line_unchanged(tmp_path: Path) -> None:
    journal = EpisodeJournal(tmp_path / "j.jsonl", CONDITIONS, commit="abc1234")
    journal.start(resume=False)
    failed = a_result(1, success=False)
    journal.append(a_result(0))
    journal.append(failed)
    journal.close()
    found = journal.load()
    assert list(found.results) == [episode_key(a_result(0).episode), episode_key(failed.episode)]
    back = found.results[episode_key(failed.episode)]
    assert math.isinf(back.distance_to_goal_m) and math.isnan(back.tick_p95_ms)  # inf and NaN survive
    assert isinstance(back.episode.start, tuple) and isinstance(back.trajectory[0], tuple)
    # every field, the fault records included (NaN != NaN, so compared as written)
    assert json.dumps(asdict(back)) == json.dumps(asdict(failed))
    assert back.faults == failed.faults and back.episode == failed.episode
    assert found.commits() == {"abc1234": 2} and found.unreadable == 0


def test_a_torn_line_and_other_conditions_are_skipped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    other = EpisodeJournal(path, {**CONDITIONS, "max_time_s": 400.0}, commit="old0000")
    other.start(resume=False)
    other.append(a_result(0))
    other.close()
    journal = EpisodeJournal(path, CONDITIONS, commit="new0000")
    journal.start(resume=True)
    journal.append(a_result(1))
    journal.append(a_result(2, success=False))
    journal.append(a_result(2))  # the same episode again: the later line counts
    journal.close()
    with path.open("a") as f:  # killed while writing a line
        f.write(json.dumps({"v": 1, "conditions": CONDITIONS, "result": {}})[:40])
    found = journal.load()
    assert sorted(r.episode.index for r in found.results.values()) == [1, 2]
    assert found.results[episode_key(a_result(2).episode)].success
    assert found.other_conditions == 1 and found.unreadable == 1
    assert found.commits() == {"new0000": 2}


def test_a_fresh_run_keeps_the_old_journal_beside_it(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    for commit in ("first00", "second0"):
        journal = EpisodeJournal(path, CONDITIONS, commit=commit)
        journal.start(resume=False)
        journal.append(a_result(0))
        journal.close()
    assert EpisodeJournal(path, CONDITIONS).load().commits() == {"second0": 1}
    assert EpisodeJournal(path.with_name("j.jsonl.prev"), CONDITIONS).load().commits() == {"first00": 1}


def test_the_map_digest_follows_the_bytes_not_the_place(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        (d / "images").mkdir(parents=True)
        (d / "map.json").write_text('{"rooms": []}')
        (d / "images" / "t0.png").write_bytes(b"\x89PNG")
    assert files_digest(a) == files_digest(b)
    (b / "images" / "t0.png").write_bytes(b"\x89PNG!")
    assert files_digest(a) != files_digest(b)


def test_result_from_dict_rejects_a_line_without_an_episode() -> None:
    with pytest.raises(KeyError):
        result_from_dict({"success": True})


@pytest.mark.slow  # three short baseline episodes in the simulator
def test_resume_runs_only_the_episodes_the_journal_lacks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main

    args = ["eval", "missions", "--world", "warehouse-4", "--variants", "base", "--jobs", "1",
            "--methods", "amcl", "--max-time", "4", "--out", str(tmp_path)]
    assert main([*args, "--episodes", "1"]) == 0
    first = capsys.readouterr().out
    assert "#00" in first
    journal = tmp_path / "missions-warehouse-4.journal.jsonl"
    (line,) = journal.read_text().splitlines()
    assert main([*args, "--episodes", "2", "--resume"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("resume: 1 of 2 episodes from ")
    assert "#00" not in out and "#01" in out  # only the new episode ran
    assert "2 episodes; 1 run in " in out and ", 1 from the journal" in out
    assert journal.read_text().splitlines()[0] == line  # appended to, never rewritten
    report = json.loads((tmp_path / "missions-warehouse-4.json").read_text())
    assert [e["episode"]["index"] for e in report["episodes"]] == [0, 1]  # the plan's order
    assert report["episodes"][0]["time_s"] == json.loads(line)["result"]["time_s"]
    md = (tmp_path / "missions-warehouse-4.md").read_text()
    assert "(`--resume` took 1 from the journal)" in md and "| amcl | base | 2 |" in md
    # another time limit is another condition: nothing is reused
    assert main([*args, "--episodes", "1", "--max-time", "3", "--resume"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("resume: 0 of 1 episodes") and "2 lines of other conditions skipped" in out
