"""Property-based fuzz targets (hypothesis), shared by ``tests/test_fuzz.py`` (a few hundred
cases each, in CI) and ``bench/fuzz.py`` (10⁵ cases each, for the record).

Each target states the contract a hostile input must not break:

- decoders: any byte string is a message of the asked type or one :class:`SchemaError`;
- config: any override table and any file bytes are a :class:`DaemonConfig` or one
  :class:`ConfigError` whose message starts with the key or the file;
- tracker: any sequence of frames (any sequence numbers, stamps, sources, values, flags) is
  taken without raising, and what it then reports is finite;
- controller step: any finite scene gives finite setpoints within the speed limits, step
  after step.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from asfm.daemon.config import ConfigError, DaemonConfig, load_config
from asfm.daemon.controller import ControllerState, Scene, step
from asfm.daemon.model.params import ControllerParams
from asfm.daemon.tracker import Tracker
from asfm.schemas import MESSAGES, Body, MocapFrame, SchemaError, decode, encode

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# ------------------------------------------------------------------------------ decoders

_sample = MocapFrame(seq=7, stamp_s=12.5, source="sim", bodies=[
    Body(name="human", kind="human", position=(1.0, 2.0, 1.7)),
    Body(name="drone1", kind="drone", position=(0.0, 1.0, 1.8), orientation=(0.0, 0.0, 0.7, 0.7)),
])
VALID = encode(_sample)


@st.composite
def hostile_bytes(draw) -> bytes:
    """Random bytes, or a valid frame with bytes flipped, cut or spliced (closer to the parser)."""
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.binary(max_size=512))
    b = bytearray(VALID)
    if kind == 1:
        for _ in range(draw(st.integers(1, 6))):
            b[draw(st.integers(0, len(b) - 1))] = draw(st.integers(0, 255))
        return bytes(b)
    if kind == 2:
        return bytes(b[: draw(st.integers(0, len(b)))])
    at = draw(st.integers(0, len(b)))
    return bytes(b[:at]) + draw(st.binary(max_size=64)) + bytes(b[at:])


def check_decoders(data: bytes) -> None:
    for cls in MESSAGES:
        try:
            msg = decode(cls, data)
        except SchemaError as exc:
            assert str(exc).split(" ", 2)[1] in (cls.__name__, f"{cls.__name__}:"), str(exc)
        else:
            assert isinstance(msg, cls)
            again = encode(msg)  # what decodes re-encodes to the same message (bytes: NaN ≠ NaN)
            assert encode(decode(cls, again)) == again


# ------------------------------------------------------------------------------ config

_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-10**20, 10**20), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.lists(st.floats(-100, 100), max_size=4),
)
def _config_tables():
    from msgspec import inspect as mi

    def table(info, depth):
        fields = {}
        for f in info.fields:
            tp = f.type.type if isinstance(f.type, mi.Metadata) else f.type
            if isinstance(tp, mi.StructType | mi.DataclassType) and depth < 3:
                fields[f.encode_name] = st.one_of(table(tp, depth + 1), _leaf)
            else:
                fields[f.encode_name] = _leaf
        names = list(fields) + ["no_such_key"]
        return st.lists(st.sampled_from(names), max_size=4, unique=True).flatmap(
            lambda ks: st.fixed_dictionaries({k: fields.get(k, _leaf) for k in ks}))

    return table(mi.type_info(DaemonConfig), 0)


config_overrides = _config_tables()


def check_config_overrides(over: dict) -> None:
    try:
        cfg = load_config(None, over)
    except ConfigError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg, msg
        first = msg.split(":", 1)[0].split("[", 1)[0].split(".", 1)[0]
        assert first in over or first in ("bodies", "control", "model", "supervisor"), msg
    else:
        assert isinstance(cfg, DaemonConfig)
        assert math.isfinite(cfg.control.rate_hz) and cfg.control.rate_hz > 0


def check_config_file(tmp_dir, data: bytes) -> None:
    p = tmp_dir / "fuzz.toml"
    p.write_bytes(data)
    try:
        load_config(p)
    except ConfigError as exc:
        assert "\n" not in str(exc) or "not valid TOML" in str(exc)


# ------------------------------------------------------------------------------ tracker

_coord = st.one_of(st.floats(-20, 20), st.floats(allow_nan=True, allow_infinity=True))
_body = st.builds(
    Body, name=st.sampled_from(["human", "drone1", "ped0", "ped1", "post"]),
    kind=st.sampled_from(["human", "pedestrian", "drone", "obstacle"]),
    position=st.tuples(_coord, _coord, _coord),
    orientation=st.one_of(st.just((0.0, 0.0, 0.0, 1.0)), st.tuples(_coord, _coord, _coord, _coord)),
    valid=st.booleans(),
)
_frame = st.builds(
    lambda seq, dstamp, source, bodies: (seq, dstamp, source, bodies),
    st.one_of(st.integers(0, 2**63 - 1), st.integers(0, 50)),
    st.one_of(st.floats(-0.05, 0.05), st.floats(allow_nan=True, allow_infinity=True)),
    st.sampled_from(["a", "b", "sim"]),
    st.lists(_body, max_size=6),
)
frame_sequences = st.lists(_frame, min_size=1, max_size=30)


def check_tracker(events) -> None:
    tr = Tracker()
    recv = 1000.0
    for seq, dstamp, source, bodies in events:
        recv += 0.01
        tr.ingest(MocapFrame(seq=seq, stamp_s=recv + dstamp, source=source, bodies=bodies), recv)
    c = tr.counters
    assert c.frames == len(events)
    for t in tr.tracks.values():
        assert np.isfinite(t.pos).all() and np.isfinite(t.vel).all()
    sc = tr.scene(recv + 0.01)
    if sc is not None:
        for a in (sc.drone_pos, sc.human_pos, sc.drone_vel, sc.human_vel, sc.human_history, sc.people_pos,
                  sc.cylinders, sc.boxes):
            assert np.isfinite(a).all()
    for name in ("human", "drone1", "nobody"):
        assert isinstance(tr.stale_cause(name, recv), str)


# ------------------------------------------------------------------------------ controller step

_PARAMS = ControllerParams()
_v = st.floats(-4, 4)
_p = st.floats(-45, 45)


@st.composite
def scenes(draw):
    n_people = draw(st.integers(0, 6))
    n_cyl = draw(st.integers(0, 2))
    f = st.floats

    def arr(shape, lo, hi):
        return np.array(draw(st.lists(f(lo, hi), min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
                        ).reshape(shape)

    human = np.r_[arr(2, -40, 40), 0.0]
    hist = human[:2] + np.cumsum(arr((8, 2), -0.8, 0.8), axis=0)[::-1]  # the shipped model reads 8
    drone = np.r_[human[:2] + arr(2, -6, 6), draw(f(0.0, 4.0))]
    people = np.c_[drone[:2] + arr((n_people, 2), -3, 3), np.zeros(n_people)]
    cyl = np.c_[drone[:2] + arr((n_cyl, 2), -4, 4), arr(n_cyl, 0.1, 1.5), arr(n_cyl, 0.5, 3.0)]
    scene = Scene(
        drone_pos=drone, drone_vel=np.r_[arr(2, -3, 3), draw(f(-1, 1))], human_pos=human,
        human_vel=np.r_[arr(2, -2, 2), 0.0], human_history=hist, people_pos=people,
        people_mask=np.array(draw(st.lists(st.booleans(), min_size=n_people, max_size=n_people)), dtype=bool),
        cylinders=cyl, cylinders_mask=np.ones(n_cyl, dtype=bool), boxes=np.zeros((0, 6)),
        boxes_mask=np.zeros(0, dtype=bool), people_vel=np.c_[arr((n_people, 2), -2, 2), np.zeros(n_people)],
    )
    steps = draw(st.integers(1, 4))
    return scene, steps


def check_step(case, predictor) -> None:
    scene, steps = case
    p = _PARAMS
    state = ControllerState.initial(scene, p)
    g, sh = p.guards, p.shaping
    vh_max = max(sh.max_speed_h_mps, g.escape_speed_mps, g.return_speed_mps) * (1 + 1e-9) + 1e-9
    vz_max = max(sh.max_speed_v_mps, g.escape_speed_mps, g.return_speed_mps) * (1 + 1e-9) + 1e-9
    for _ in range(steps):
        out, state = step(scene, state, p, predictor)
        v = out.velocity
        assert np.isfinite(v).all() and np.isfinite(out.yaw).all(), v
        assert math.hypot(v[0], v[1]) <= vh_max and abs(v[2]) <= vz_max, v
        scene = Scene(**{**scene.__dict__, "drone_pos": scene.drone_pos + v * p.dt_s, "drone_vel": v})


def fuzz_settings(n: int, *, derandomize: bool = True):
    """The suite's settings: the same cases on every run (a CI run must not pass or fail by
    draw), so exploring new cases is ``bench/fuzz.py``'s job (``derandomize=False``)."""
    return settings(max_examples=n, derandomize=derandomize, **SETTINGS)


__all__ = ["check_config_file", "check_config_overrides", "check_decoders", "check_step",
           "check_tracker", "config_overrides", "frame_sequences", "fuzz_settings", "hostile_bytes",
           "scenes"]
