"""Property-based fuzzing of every decoder, the config loader, the tracker and the controller
step (the targets and their contracts: tests/fuzz_targets.py). CI runs a few hundred cases per
target; ``bench/fuzz.py`` runs 10⁵ each."""

import os

import pytest
from fuzz_targets import (
    check_config_file,
    check_config_overrides,
    check_decoders,
    check_step,
    check_tracker,
    config_overrides,
    frame_sequences,
    fuzz_settings,
    hostile_bytes,
    scenes,
)
from hypothesis import example, given
from hypothesis import strategies as st

from asfm.sim.world import default_predictor

N = int(os.environ.get("ASFM_FUZZ_EXAMPLES", "300"))
PREDICTOR = default_predictor()


@fuzz_settings(N)
@given(hostile_bytes())
def test_any_bytes_decode_to_a_message_or_one_schema_error(data):
    check_decoders(data)


@fuzz_settings(N)
@given(config_overrides)
@example({"model_file": "\n"})  # a control character in a path once broke the one-line rule
@example({"model_file": "a\x00b"})  # and a NUL byte raised ValueError out of the loader
@example({"model_file": "~no-such-user-asfm/p.toml"})
@pytest.mark.slow
def test_any_config_table_loads_or_names_its_key(over):
    check_config_overrides(over)


@fuzz_settings(N // 3)
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_any_config_file_loads_or_is_one_error(tmp_path_factory, data):
    check_config_file(tmp_path_factory.mktemp("cfg"), data)


@fuzz_settings(N)
@given(frame_sequences)
def test_any_frames_leave_the_tracker_finite(events):
    check_tracker(events)


@fuzz_settings(N)
@given(scenes())
def test_any_finite_scene_gives_finite_setpoints_within_limits(case):
    check_step(case, PREDICTOR)
