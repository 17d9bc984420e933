"""`roomnav bench hal`: the hardware layer's hot paths, measured in this process.

S300 parse and encode throughput (the scanner sends 25 telegrams/s; the parser should do over
1,000/s on one core), and the CAN round trip from a velocity command to the emulated drive's
velocity feedback on python-can's virtual bus.
"""

from __future__ import annotations

from app.bench import can as can_bench
from app.bench import render
from app.bench import s300 as s300_bench
from app.config import Config


def main(cfg: Config, quick: bool = False) -> str:
    rows = s300_bench.rows(quick) + can_bench.rows(quick)
    return render("roomnav bench hal", rows)
