"""Field diagnostics: checks that each say PASS / WARN / FAIL with the number they measured.

Each device module (``app.diag.lidar``, ``.drives``, ``.camera``) returns a list of ``Check``;
the CLI prints them as a table (or JSON) and exits non-zero when any check failed.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Iterable
from dataclasses import dataclass


class Verdict(enum.Enum):
    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"


@dataclass(frozen=True, slots=True)
class Check:
    """One measured fact: ``value`` is what was measured, ``limit`` what it is judged against."""

    device: str
    name: str
    verdict: Verdict
    value: str = ""
    limit: str = ""
    detail: str = ""

    def as_dict(self) -> dict[str, str]:
        return {
            "device": self.device,
            "check": self.name,
            "verdict": self.verdict.value,
            "value": self.value,
            "limit": self.limit,
            "detail": self.detail,
        }


def judge(ok: bool, warn: bool = False) -> Verdict:
    """PASS when ok, else WARN if the shortfall is only a warning, else FAIL."""
    if ok:
        return Verdict.PASS
    return Verdict.WARN if warn else Verdict.FAIL


def failed(checks: Iterable[Check]) -> bool:
    return any(c.verdict is Verdict.FAIL for c in checks)


def render_table(checks: list[Check]) -> str:
    headers = ("device", "check", "result", "value", "limit", "detail")
    rows = [(c.device, c.name, c.verdict.value, c.value, c.limit, c.detail) for c in checks]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    line = "  ".join(h.upper().ljust(w) for h, w in zip(headers, widths, strict=True)).rstrip()
    out = [line, "  ".join("-" * w for w in widths).rstrip()]
    out += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    n_fail = sum(c.verdict is Verdict.FAIL for c in checks)
    n_warn = sum(c.verdict is Verdict.WARN for c in checks)
    out.append(f"{len(checks)} checks: {len(checks) - n_fail - n_warn} pass, {n_warn} warn, {n_fail} fail")
    return "\n".join(out)


def render_json(checks: list[Check]) -> str:
    return json.dumps(
        {"ok": not failed(checks), "checks": [c.as_dict() for c in checks]},
        indent=2,
    )
