"""Fuzzing the inputs that come from outside the process (issue #8, "Bad input"); docs/reliability.md.

Four targets, each a parser or loader with a documented way of refusing bad input: ``s300``
(``hal.sick_s300.S300Parser.feed``), ``control`` (``app.control.parse_request`` and the
``ControlServer``), ``map`` (``app.topomap.load_map``) and ``config`` (``app.config.load_config``).
Every input is derived from (seed, target, index) alone, so a run is deterministic for a seed
whatever ``jobs`` is, and any input is reproduced from its index. Outcomes: ``accepted``,
``rejected``, ``crash`` and ``hang``; each crash signature keeps a few reproducers.

The modules:

* ``app.fuzz.base``: what the others share: the outcomes, ``ABORT_S``, ``FuzzInput``,
  ``CorpusError``, ``PropertyViolation``;
* ``app.fuzz.mutators``: the byte mutators and the JSON/TOML tree mutators and dumpers
  (``mutate_bytes``, ``mutate_tree``, ``dump_json``, ``dump_toml``);
* ``app.fuzz.targets``: the four targets (``S300Target``, ``ControlTarget``, ``MapTarget``,
  ``ConfigTarget``), what each makes and what each accepts, ``TARGETS`` and ``SHARES``;
* ``app.fuzz.runner``: running inputs (``run_one``, ``run_range``, ``run_fuzz``), crash and hang
  detection, reproducers (``replay``), the worker processes and the table (``format_table``).

The names other code uses are re-exported here (a saved reproducer does ``from app.fuzz import
replay``). A test that monkeypatches a constant patches the module that reads it (``HANG_CPU_S``
and the ``ABORT_S`` of ``_Alarm``: ``app.fuzz.runner``), not this package.

Only the standard library and numpy drive the fuzzing; the code under test brings its own imports.
"""

from __future__ import annotations

from app.fuzz.base import (
    ABORT_S,
    ACCEPTED,
    CRASH,
    HANG,
    REJECTED,
    CorpusError,
    FuzzInput,
    PropertyViolation,
)
from app.fuzz.mutators import Pairs, Raw, dump_json, dump_toml, mutate_bytes, mutate_tree
from app.fuzz.runner import (
    CHUNK,
    HANG_CPU_S,
    KEEP_PER_SIGNATURE,
    CrashRecord,
    TargetResult,
    check_corpus,
    format_table,
    left_in_flight,
    replay,
    run_fuzz,
    run_one,
    run_range,
    split_inputs,
)
from app.fuzz.runner import _Alarm as _Alarm
from app.fuzz.targets import (
    DEMO_MAP,
    PROTOCOL_CODES,
    REPO,
    SERVER_EVERY,
    SERVER_MAX_BYTES,
    SHARES,
    TARGET_TYPES,
    TARGETS,
    ConfigTarget,
    ControlTarget,
    MapTarget,
    S300Target,
    Target,
    mini_map,
)
from app.fuzz.targets import _input_rng as _input_rng
from app.fuzz.targets import _non_finite as _non_finite

__all__ = [
    "ABORT_S",
    "ACCEPTED",
    "CHUNK",
    "CRASH",
    "DEMO_MAP",
    "HANG",
    "HANG_CPU_S",
    "KEEP_PER_SIGNATURE",
    "PROTOCOL_CODES",
    "REJECTED",
    "REPO",
    "SERVER_EVERY",
    "SERVER_MAX_BYTES",
    "SHARES",
    "TARGETS",
    "TARGET_TYPES",
    "ConfigTarget",
    "ControlTarget",
    "CorpusError",
    "CrashRecord",
    "FuzzInput",
    "MapTarget",
    "Pairs",
    "PropertyViolation",
    "Raw",
    "S300Target",
    "Target",
    "TargetResult",
    "check_corpus",
    "dump_json",
    "dump_toml",
    "format_table",
    "left_in_flight",
    "mini_map",
    "mutate_bytes",
    "mutate_tree",
    "replay",
    "run_fuzz",
    "run_one",
    "run_range",
    "split_inputs",
]
