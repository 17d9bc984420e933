"""One-off: the 40 roomnav episodes of reports/2026-12-21/w8-roomnav-s6 (base, obstacles; commit
8d0803b, --max-time 600) as journal lines, so that `--resume` does not run them again.

Checked before: plan_episodes gives these 40 episodes the same seeds and start poses with the
full variant list as with "base,obstacles", and no file under app/ or hal/ changed between
8d0803b and the commit that runs the rest. Their trajectories were not kept in that report, so
the roomnav base and obstacles plots of the full report have none for these episodes.

    python reports/2026-12-21/w8-full/import_s6.py OUT_DIR
"""

import json
import sys
from pathlib import Path

from app.demo import demo_map_dir
from app.eval_journal import EpisodeJournal, files_digest, result_from_dict

src = Path(__file__).resolve().parent.parent / "w8-roomnav-s6" / "missions-warehouse-8.json"
report = json.loads(src.read_text())

conditions = {"map": files_digest(demo_map_dir("warehouse-8")), "config": None, "max_time_s": 600.0,
              "faults": None}
journal = EpisodeJournal(Path(sys.argv[1]) / "missions-warehouse-8.journal.jsonl", conditions,
                         commit="8d0803b")
journal.start(resume=True)
for e in report["episodes"]:
    journal.append(result_from_dict({**e, "trajectory": []}))
journal.close()
sys.stdout.write(f"{len(report['episodes'])} episodes from {src} -> {journal.path}\n")
