"""Body map files: the shipped example, patterns, one warning per unknown body, clear errors."""

import logging
from pathlib import Path

import pytest

from asfm.drivers.mocap.bodymap import BodyMapError, load_body_map, parse_body_map
from asfm.drivers.mocap.common import FrameBuilder
from asfm.schemas import Box, Cylinder

EXAMPLE = Path(__file__).parent.parent / "deploy" / "bodies.example.toml"


def test_example_body_map():
    bm = load_body_map(EXAMPLE)
    assert bm.lookup("Helmet").name == "human" and bm.lookup("Helmet").kind == "human"
    assert bm.lookup("Quad1").kind == "drone"
    ped = bm.lookup("Ped7")
    assert ped.name == "Ped7" and ped.kind == "pedestrian"
    assert bm.lookup("Pillar").shape == Cylinder(radius_m=0.25, height_m=3.0)
    assert bm.lookup("Table").shape == Box(size_m=(1.6, 0.8, 0.75))


def test_unknown_body_warned_once(caplog):
    bm = parse_body_map({"bodies": {"a": {"kind": "human"}}})
    with caplog.at_level(logging.WARNING, logger="asfm.mocap"):
        for _ in range(5):
            assert bm.lookup("ghost") is None
    msg = "rigid body 'ghost' is not in the body map: ignored"
    assert [r.message for r in caplog.records].count(msg) == 1
    assert bm.unknown == {"ghost"}


def test_frame_builder_untracked_keeps_last_pose():
    bm = parse_body_map({"bodies": {"H": {"kind": "human", "name": "human"}}})
    fb = FrameBuilder(bm, "y-up", "t")
    f1 = fb.build(1, 1.0, [("H", (1.0, 1.7, -2.0), (0.0, 0.0, 0.0, 1.0), True),
                           ("X", (0, 0, 0), (0, 0, 0, 1), True)])
    assert [b.name for b in f1.bodies] == ["human"] and f1.bodies[0].position == (1.0, 2.0, 1.7)
    f2 = fb.build(2, 2.0, [("H", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), False)])
    assert f2.bodies[0].valid is False and f2.bodies[0].position == (1.0, 2.0, 1.7)
    f3 = fb.build(3, 3.0, [("H", (float("nan"),) * 3, (0.0, 0.0, 0.0, 1.0), True)])  # tracked but NaN
    assert f3.bodies[0].valid is False


@pytest.mark.parametrize("text,match", [
    ("[bodies.a]\nkind = 'robot'\n", "kind must be one of"),
    ("[bodies.a]\nkind = 'human'\nshape = { type = 'cylinder', radius_m = 0.3 }\n", "only for kind"),
    ("[bodies.a]\nkind = 'obstacle'\nshape = { type = 'cone', radius_m = 0.3 }\n", "shape"),
    ("[bodies.a]\nkind = 'obstacle'\nshape = { type = 'cylinder', radius_m = -1 }\n", "shape"),
    ("[bodies.a]\nkind = 'human'\ncolour = 'red'\n", "unknown key"),
    ("[bodies.a]\nkind = 'human'\nname = 'x'\n[bodies.b]\nkind = 'drone'\nname = 'x'\n", "both published"),
    ("[people.a]\nkind = 'human'\n", "unknown top-level"),
    ("[bodies.'P*']\nkind = 'pedestrian'\nname = 'p'\n", "pattern keeps"),
    ("bodies = 3\n", "no \\[bodies"),
    ("[bodies.a\n", "body map"),
])
def test_bad_body_maps_name_the_problem(tmp_path, text, match):
    p = tmp_path / "b.toml"
    p.write_text(text)
    with pytest.raises(BodyMapError, match=match):
        load_body_map(p)


def test_missing_file():
    with pytest.raises(BodyMapError, match="No such file"):
        load_body_map("/nonexistent/bodies.toml")
