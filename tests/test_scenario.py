"""Scenario files: typed decoding with one-line errors, the generated reference, and the one
obstacle shape (scenario rows → simulated mocap bodies → the model's rows, exactly)."""

import math
import re
from pathlib import Path

import msgspec
import numpy as np
import pytest

from asfm.schemas import Box, Cylinder, decode, encode, shapes, tunables
from asfm.sim.feed import obstacle_bodies
from asfm.sim.scenario import Scenario, ScenarioError, load_scenario, reference_markdown, scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "scenario-reference.md"
BASE = {"area": {"x": [0, 10], "y": [0, 10]}, "human": {"waypoints": [[1, 1], [9, 9]]}}


def test_the_shipped_reference_is_the_generated_one():
    text = DOC.read_text(encoding="utf-8")
    m = re.search(r"<!-- generated: asfm sim scenario --reference -->\n(.*?)<!-- end generated -->",
                  text, re.S)
    assert m, f"{DOC} has no generated section"
    assert m.group(1) == reference_markdown(), f"{DOC} is stale: paste asfm sim scenario --reference"


def test_the_reference_lists_every_key_with_unit_default_and_range():
    rows = {d.key: d for d in tunables.fields(Scenario)}
    assert {"area.x", "fence.min", "obstacles.boxes[].min", "human.speed_mps", "pedestrians.count",
            "drone.start"} <= set(rows)
    sp = rows["human.speed_mps"]
    assert (sp.type, sp.unit, sp.default, sp.range) == ("float", "m/s", "1.1", "(0, 3]")
    assert rows["area.x"].default == "required" and rows["pedestrians.count"].range == "[0, 100000]"


@pytest.mark.parametrize(("change", "line"), [
    ({"obstacles": {"cylinders": [{"x": 1, "y": 1, "radius": "big", "height": 2}]}},
     "obstacles.cylinders[0].radius: expected a number, got 'big'"),
    ({"obstacles": {"cylinders": [{"x": 1, "y": 1, "radius": -1, "height": 2}]}},
     "obstacles.cylinders[0].radius: must be in (0, 100] m, got -1"),
    ({"obstacles": {"cylinders": [{"x": 1, "y": 1, "height": 2}]}}, "obstacles.cylinders[0].radius: missing"),
    ({"obstacles": {"boxes": [{"min": [1, 1, 2], "max": [2, 2, 1]}]}},
     "obstacles.boxes[0].max: must be above min on every axis"),
    ({"obstacles": {"boxes": [{"min": [1, 1, -1], "max": [2, 2, 1]}]}},
     "obstacles.boxes[0].min[2]: must be in [0, 10000] m, got -1"),
    ({"pedestrians": {"cout": 3}},
     "pedestrians.cout: unknown key (expected one of: count, drone_reaction, speed_mps, speed_sd_mps)"),
    ({"pedestrians": {"count": -3}}, "pedestrians.count: must be in [0, 100000], got -3"),
    ({"pedestrians": {"count": 2.5}}, "pedestrians.count: expected an integer, got 2.5"),
    ({"colour": "red"}, "colour: unknown key"),
    ({"human": {"waypoints": [[1, 1], [20, 9]]}}, "human.waypoints[1]: [20, 9] lies outside the area"),
    ({"human": {"waypoints": [[1, 1], [2, math.nan]]}},
     "human.waypoints[1][1]: must be in [-10000, 10000] m, got nan"),
    ({"human": {"waypoints": [[1, 1], [2]]}}, "human.waypoints[1]: expected a list of 2 numbers, got [2]"),
    ({"human": {"speed_mps": 5}}, "human.speed_mps: must be in (0, 3] m/s, got 5"),
    ({"human": {"loop": "yes"}}, "human.loop: expected true or false, got 'yes'"),
    ({"human": {}}, "human.waypoints: empty and human.random_waypoints is 0"),
    ({"area": {"x": [3, 1], "y": [0, 1]}}, "area.x: must be [low, high] with low < high, got [3.0, 1.0]"),
    ({"area": {"x": [0, 10]}}, "area.y: missing (required)"),
    ({"area": 5}, "area: expected a table, got 5"),
    ({"fence": {"min": [0, 0, 5], "max": [1, 1, 4]}}, "fence.max: must be above min on every axis"),
    ({"drone": {"start": [0, 0]}}, "drone.start: expected a list of 3 numbers, got [0, 0]"),
    ({"name": ""}, "name: must not be empty, got ''"),
    ({"seed": -1}, "seed: must be in [0, 4294967295], got -1"),
    ({"duration_s": math.inf}, "duration_s: must be in (0, 86400] s, got inf"),
])
def test_a_bad_value_is_one_line_that_starts_with_its_key(change, line):
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict({**BASE, **change})
    msg = str(exc.value)
    assert msg.startswith(line) and "\n" not in msg, msg


def test_a_missing_area_and_a_bad_file_name_the_key_and_the_file(tmp_path):
    with pytest.raises(ScenarioError, match=r"^area: missing \(required\)$"):
        scenario_from_dict({"human": BASE["human"]})
    bad = tmp_path / "bad.toml"
    bad.write_text("[area]\nx = [0.0, 1.0]\ny = [0.0, 1.0]\n"
                   "[human]\nwaypoints = [[0.5, 0.5]]\nspeed_mps = 9.0\n")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(bad)
    assert str(exc.value) == f"human.speed_mps: must be in (0, 3] m/s, got 9.0 (in {bad})"
    bad.write_text("[area\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)


def test_shipped_scenarios_keep_the_flat_view_and_density():
    s = load_scenario("plaza")
    assert s.x_bounds == (-10.0, 10.0) and s.pedestrians == 4 and s.human_speed_mps == 1.1
    assert s.fence == ((-11.0, -9.0, 0.3), (11.0, 9.0, 4.0))  # the default: area + 1 m, z 0.3..4 m
    assert s.cylinder_array().shape == (3, 4) and s.box_array().tolist() == [[2.0, -1.0, 0.0, 3.5, 1.0, 2.5]]
    d = s.with_density(0.1)
    assert d.pedestrians == 32 and d.area == s.area and s.pedestrians == 4
    with pytest.raises(ScenarioError, match="^density: "):
        s.with_density(-1.0)
    assert msgspec.convert(msgspec.to_builtins(s), Scenario) == s  # the tables round-trip


def _scene_with_boxes(boxes):
    return scenario_from_dict({**BASE, "obstacles": {
        "cylinders": [{"x": 2.0, "y": 3.0, "radius": 0.4, "height": 2.2}], "boxes": boxes}})


def test_the_simulated_feed_carries_every_obstacle_exactly_a_floating_box_included():
    """Scenario rows → mocap bodies (the simulated feed) → the model's rows: the same numbers,
    including the bottom of a box above the floor (which the feed used to drop to 0)."""
    scn = _scene_with_boxes([{"min": [5.0, 5.0, 0.0], "max": [7.0, 6.0, 2.5]},
                             {"min": [1.0, 6.0, 2.1], "max": [4.0, 6.5, 2.4]}])  # a beam overhead
    cyl, box = [], []
    for body in obstacle_bodies(scn):
        kind, row = shapes.rows_of(body.position, decode(type(body), encode(body)).shape)
        (cyl if kind == "cylinder" else box).append(row)
    np.testing.assert_allclose(np.array(cyl), scn.cylinder_array())
    np.testing.assert_allclose(np.array(box), scn.box_array())


def test_wire_shapes_and_rows_convert_both_ways_and_a_floor_box_encodes_as_before():
    for kind, row in (("cylinder", (1.0, -2.0, 0.3, 3.0)), ("box", (-1.0, 2.0, 0.5, 1.0, 3.0, 1.5))):
        b = shapes.body_of("o", kind, row)
        assert shapes.rows_of(b.position, b.shape) == (kind, pytest.approx(row))
        rel = shapes.rows_of((0.0, 0.0, 0.0), b.shape)[1]
        assert shapes.place(kind, rel, *b.position[:2]) == pytest.approx(row)
        x, y = np.array([b.position[0], 0.0]), np.array([b.position[1], 0.0])
        np.testing.assert_allclose(shapes.place(kind, np.array([rel, rel]), x, y), [row, rel])
    floor_box = msgspec.msgpack.decode(encode(Box(size_m=(1.0, 1.0, 1.0))))
    assert floor_box == {"type": "box", "size_m": [1.0, 1.0, 1.0]}  # what receivers decoded before
    assert decode(Box, encode(Box(size_m=(1.0, 1.0, 1.0), bottom_m=2.0))).bottom_m == 2.0
    assert shapes.rows_of((0.0, 0.0, 9.0), Cylinder(radius_m=0.5))[1] == (0.0, 0.0, 0.5, 3.0)  # z ignored


def test_generic_errors_join_a_post_init_key_to_its_table():
    class Inner(msgspec.Struct, forbid_unknown_fields=True):
        lo: float = 0.0
        hi: float = 1.0

        def __post_init__(self):
            if self.lo >= self.hi:
                raise ValueError("hi: must be above lo")

    class Outer(msgspec.Struct, forbid_unknown_fields=True):
        inner: list[Inner] = []

    with pytest.raises(KeyError, match=r"inner\[1\]\.hi: must be above lo"):
        tunables.convert({"inner": [{}, {"lo": 2.0}]}, Outer, error=KeyError)


def test_cli_prints_the_reference_and_checks_a_file(tmp_path, capsys):
    from asfm.cli.main import main

    assert main(["sim", "scenario", "--reference"]) == 0
    assert capsys.readouterr().out == reference_markdown()
    assert main(["sim", "scenario", "plaza"]) == 0
    assert capsys.readouterr().out.startswith("plaza: ok")
    bad = tmp_path / "b.toml"
    bad.write_text("[area]\nx = [0.0, 1.0]\ny = [0.0, 1.0]\n[human]\nwaypoints = [[0.5, 0.5]]\nspedd = 1\n")
    assert main(["sim", "scenario", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "human.spedd: unknown key" in err and "\n" not in err


def test_the_pedestrians_drone_reaction_is_a_named_choice(tmp_path):
    assert scenario_from_dict(BASE).drone_reaction == "attentive"  # the default: as from each other
    for name in ("weak", "attentive", "oblivious"):
        s = scenario_from_dict({**BASE, "pedestrians": {"count": 3, "drone_reaction": name}})
        assert s.drone_reaction == s.crowd.drone_reaction == name and s.pedestrians == 3
    bad = tmp_path / "shy.toml"
    bad.write_text('[area]\nx = [0.0, 1.0]\ny = [0.0, 1.0]\n[human]\nwaypoints = [[0.5, 0.5]]\n'
                   '[pedestrians]\ndrone_reaction = "shy"\n')
    with pytest.raises(ScenarioError) as exc:
        load_scenario(bad)
    msg = str(exc.value)
    assert msg.startswith("pedestrians.drone_reaction: ") and "'shy'" in msg and "\n" not in msg
    with pytest.raises(ScenarioError, match="^pedestrians.drone_reaction: expected a string"):
        scenario_from_dict({**BASE, "pedestrians": {"drone_reaction": 1}})
    # The sweep's override checks the name the same way and leaves the rest of the scene alone.
    s = load_scenario("plaza")
    o = s.with_drone_reaction("oblivious")
    assert o.drone_reaction == "oblivious" and o.replace(crowd=s.crowd) == s
    assert s.drone_reaction == "attentive"
    with pytest.raises(ScenarioError) as exc:
        s.with_drone_reaction("shy")
    assert str(exc.value) == ("pedestrians.drone_reaction: expected one of 'weak', 'attentive', "
                              "'oblivious', got 'shy'")
