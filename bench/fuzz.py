"""Property-based fuzzing at volume: every target of ``tests/fuzz_targets.py`` for N cases.

    python bench/fuzz.py [--cases 100000] [--only decoders,config,config_file,tracker,step]

The same contracts as ``tests/test_fuzz.py`` (which CI runs with a few hundred cases each):
any bytes decode to a message or one SchemaError; any config table or file loads or is one
ConfigError naming its key; any frames leave the tracker finite; any finite scene gives finite
setpoints within the limits. Prints cases, wall time and cases/s per target, and the first
counterexample if a contract breaks (exit status 1).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

from hypothesis import given
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import fuzz_targets as ft  # noqa: E402

from asfm.sim.world import default_predictor  # noqa: E402


def targets(n: int, tmp: Path):
    pred = default_predictor()
    s = ft.fuzz_settings(n, derandomize=False)
    yield "decoders", s(given(ft.hostile_bytes())(ft.check_decoders))
    yield "config", s(given(ft.config_overrides)(ft.check_config_overrides))
    yield "config_file", s(given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))(
        lambda data: ft.check_config_file(tmp, data)))
    yield "tracker", s(given(ft.frame_sequences)(ft.check_tracker))
    yield "step", s(given(ft.scenes())(lambda case: ft.check_step(case, pred)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=100_000, help="cases per target (default 100000)")
    ap.add_argument("--only", default="", help="comma-separated targets (default all)")
    args = ap.parse_args()
    only = {x for x in args.only.split(",") if x}
    logging.disable(logging.CRITICAL)  # the tracker's rate-limited warnings: not what is measured
    os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", tempfile.mkdtemp(prefix="asfm-fuzz-"))
    print(f"{'target':<12} {'cases':>8} {'wall s':>8} {'cases/s':>9}  result")
    status = 0
    with tempfile.TemporaryDirectory() as d:
        for name, fn in targets(args.cases, Path(d)):
            if only and name not in only:
                continue
            t0 = time.perf_counter()
            try:
                fn()
                result = "ok"
            except Exception as exc:  # hypothesis re-raises the shrunk counterexample
                first = (str(exc).splitlines() or [""])[0][:200]
                result = f"BROKEN: {type(exc).__name__}: {first}"
                status = 1
            dt = time.perf_counter() - t0
            print(f"{name:<12} {args.cases:>8} {dt:>8.1f} {args.cases / dt:>9.0f}  {result}", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
