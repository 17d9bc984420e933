"""The episode journal of `roomnav eval missions`: one JSON line per finished episode.

A full evaluation (warehouse-8, both methods, five variants, 20 episodes: 200 episodes) takes
hours of both cores; the report is written only at the end. The journal is written as each episode
finishes (a line, flushed and fsynced), so a run that is stopped or killed keeps every episode it
finished, and ``--resume`` runs only the episodes the journal lacks. An episode is reused only when
it was run under the same conditions (map, configuration, time limit, faults) and is the same
episode (world, method, variant, index, seed, start pose): the episodes are deterministic given
those, so a resumed table is the table a single run would have printed, for the same code. The
code's commit is kept on each line and the report says which commits its episodes come from.

A torn last line (the process killed while writing) and lines from other conditions are skipped
and counted, never fatal: the journal loses nothing that was written whole.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

from app.eval_missions import Episode, EpisodeResult

__all__ = ["EpisodeJournal", "JournalLoad", "episode_key", "result_from_dict"]

JOURNAL_VERSION = 1


def episode_key(ep: Episode) -> str:
    """What makes an episode the same episode: ``plan_episodes`` draws the start from the seed,
    and the goal view is drawn in the worker from the episode's seed as well."""
    start = ",".join(f"{v:.4f}" for v in ep.start)
    return f"{ep.world}/{ep.method}/{ep.variant}/{ep.index}/{ep.seed}/{start}"


def result_from_dict(d: dict[str, Any]) -> EpisodeResult:
    """An ``EpisodeResult`` back from ``asdict`` through JSON (tuples come back as lists)."""
    from app.faults import Fault, FaultRecord

    e = dict(d["episode"])
    e["start"], e["goal"] = tuple(e["start"]), tuple(e["goal"])
    faults = [FaultRecord(**{**f, "fault": Fault(**f["fault"])}) for f in d.get("faults", [])]
    rest = {k: v for k, v in d.items() if k not in ("episode", "faults", "trajectory", "fault_states")}
    return EpisodeResult(
        Episode(**e), **rest, faults=faults,
        trajectory=[(float(t), float(x), float(y), str(s)) for t, x, y, s in d.get("trajectory") or []],
        fault_states=[(float(t), str(r)) for t, r in d.get("fault_states", [])],
    )


def files_digest(path: Path) -> str:
    """SHA-256 over a map folder's files (names and bytes) or one file: the same map and model,
    wherever the checkout lies."""
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        h.update(str(p.relative_to(path) if path.is_dir() else p.name).encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def code_commit(where: Path | None = None) -> str:
    """The git commit of the code that runs the episodes, ``+dirty`` with uncommitted changes to
    tracked files; "unknown" outside a checkout (an installed package)."""
    cwd = where or Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short=7", "HEAD"], cwd=cwd, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


@dataclass
class JournalLoad:
    """What ``--resume`` found: the usable results by episode key, and what it skipped."""

    results: dict[str, EpisodeResult] = field(default_factory=dict)
    other_conditions: int = 0  # whole lines from a run with another map, config, time limit or faults
    unreadable: int = 0  # torn or corrupt lines
    commit_of: dict[str, str] = field(default_factory=dict)  # episode key -> the commit that ran it

    def commits(self, keys: set[str] | None = None) -> Counter[str]:
        """Episodes per commit, of ``keys`` (default: all)."""
        return Counter(c for k, c in self.commit_of.items() if keys is None or k in keys)


class EpisodeJournal:
    """Append-only JSON lines at ``path``; ``conditions`` are what a reused episode must share."""

    def __init__(self, path: Path, conditions: dict[str, Any], commit: str | None = None) -> None:
        self.path = path
        self.conditions = conditions
        self.commit = commit if commit is not None else code_commit()
        self._file: IO[str] | None = None

    def load(self) -> JournalLoad:
        found = JournalLoad()
        if not self.path.is_file():
            return found
        with self.path.open("r", encoding="utf-8", errors="replace") as f:
            for line in f:
                try:
                    rec = json.loads(line)
                    if not isinstance(rec, dict) or rec.get("v") != JOURNAL_VERSION:
                        raise ValueError("not a journal line")
                    if rec.get("conditions") != self.conditions:
                        found.other_conditions += 1
                        continue
                    r = result_from_dict(rec["result"])
                except (ValueError, KeyError, TypeError):
                    found.unreadable += 1
                    continue
                key = episode_key(r.episode)
                found.results[key] = r  # a rerun of the same episode: the later line counts
                found.commit_of[key] = str(rec.get("commit", "unknown"))
        return found

    def start(self, resume: bool) -> None:
        """Open for appending; a fresh run (no ``--resume``) keeps the old journal as ``.prev``."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not resume and self.path.exists():
            self.path.replace(self.path.with_name(self.path.name + ".prev"))
        self._file = self.path.open("a", encoding="utf-8")

    def append(self, r: EpisodeResult) -> None:
        if self._file is None:
            raise RuntimeError("EpisodeJournal.append before start")
        rec = {"v": JOURNAL_VERSION, "commit": self.commit, "conditions": self.conditions,
               "key": episode_key(r.episode), "result": asdict(r)}
        # NaN and inf stay JSON's extension tokens (json.loads reads them back)
        self._file.write(json.dumps(rec, default=str, allow_nan=True) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

