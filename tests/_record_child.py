"""Child process for the SIGKILL test: writes frames as fast as it can until it is killed.

Usage: python tests/_record_child.py OUT.mcap CHUNK_DURATION_S

After every chunk that reaches the disk it prints ``durable <chunks> <frames>`` (frames = how
many colour frames are in closed, fsynced chunks) and flushes stdout, so the parent knows what
must survive the kill. Frame i has timestamp i * FRAME_PERIOD_S and a colour derived from i.
When MAX_FRAMES are written it prints ``done`` and blocks on stdin: it never closes the file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.log import setup_logging
from app.recording import TOPIC_COLOR, RecordingWriter
from hal.types import Frame, Intrinsics

FRAME_PERIOD_S = 0.05
MAX_FRAMES = 20_000
INTRINSICS = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)


def frame_color(i: int) -> tuple[int, int, int]:
    """The flat colour of frame i (the parent checks it after decoding)."""
    return (i * 37) % 256, (i * 11) % 256, 128


def main() -> None:
    path, chunk_s = sys.argv[1], float(sys.argv[2])
    setup_logging("warning")  # logs to stderr: stdout carries only the protocol lines
    writer = RecordingWriter(path, chunk_duration_s=chunk_s, wall_clock=None, metadata={"clock": "test"})
    image = np.empty((48, 64, 3), dtype=np.uint8)
    chunks = 0
    for i in range(MAX_FRAMES):
        image[:] = frame_color(i)
        writer.write_frame(
            Frame(timestamp=1.0 + i * FRAME_PERIOD_S, frame_number=i, color=image, intrinsics=INTRINSICS)
        )
        durable = writer.durable
        if durable.chunks != chunks:
            chunks = durable.chunks
            sys.stdout.write(f"durable {chunks} {durable.counts.get(TOPIC_COLOR, 0)}\n")
            sys.stdout.flush()
    sys.stdout.write("done\n")
    sys.stdout.flush()
    sys.stdin.read()  # wait to be killed; never close the recording


if __name__ == "__main__":
    main()
