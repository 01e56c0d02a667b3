"""The bus protocol: layout, validation at decode, rejection reasons, fuzzed bad input."""

from __future__ import annotations

import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.protocol import codec, layout
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.codec import Decoder, Rejected, RejectionStats, encode

HOME = [0.0] * layout.ACTION_DIM


def header(robot: str = "A", seq: int = 0) -> dict:
    return {"stamp_ns": 1_700_000_000_000_000_000, "seq": seq, "robot": robot, "version": m.SCHEMA_VERSION}


def raw_command(action: list[float], **extra: object) -> bytes:
    return msgspec.msgpack.encode({"header": header(), "action": action, **extra})


def reason_of(payload: bytes, message_type: type = m.RobotCommand) -> str:
    with pytest.raises(Rejected) as info:
        Decoder(message_type).decode(payload)
    return info.value.reason


def test_layout_is_17_dims_in_documented_order() -> None:
    assert layout.ACTION_DIM == 17
    assert layout.DIM_NAMES[:3] == ("base_vx", "base_vy", "base_omega")
    assert layout.DIM_NAMES[3:9] == tuple(f"left_{j}" for j in layout.ARM_JOINTS)
    assert layout.DIM_NAMES[9] == "left_gripper"
    assert layout.DIM_NAMES[16] == "right_gripper"
    assert sorted(i for g in layout.GROUPS.values() for i in g) == list(range(17))
    assert all(d.low < d.high for d in layout.DIMS)


def test_valid_command_round_trips() -> None:
    cmd = m.RobotCommand(header=m.Header(stamp_ns=5, seq=1, robot="B"), action=[0.1] * 3 + [0.2] * 14)
    back = Decoder(m.RobotCommand).decode(encode(cmd))
    assert back == cmd


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xc1garbage", "malformed"),
        (msgspec.msgpack.encode({"header": header()}), "malformed"),  # missing action
        (raw_command(HOME[:16]), "wrong_size"),
        (raw_command([*HOME[:16], 0.0, 0.0]), "wrong_size"),
        (raw_command([math.nan, *HOME[1:]]), "non_finite"),
        (raw_command([*HOME[:5], math.inf, *HOME[6:]]), "non_finite"),
        (raw_command([0.51, *HOME[1:]]), "out_of_limits"),  # base vx limit 0.5 m/s
        (raw_command([*HOME[:9], 1.2, *HOME[10:]]), "out_of_limits"),  # gripper in [0, 1]
        (raw_command(HOME, turbo=True), "unknown_field"),
        (msgspec.msgpack.encode({"header": {**header(), "version": 2}, "action": HOME}), "unknown_version"),
        (msgspec.msgpack.encode({"header": {**header(), "version": 2}, "action": HOME, "x": 1}), "unknown_version"),
        (msgspec.msgpack.encode({"header": {**header(), "robot": "C"}, "action": HOME}), "invalid"),
        (msgspec.msgpack.encode({"header": header(), "action": ["fast"] * 17}), "malformed"),
    ],
)
def test_bad_commands_are_rejected_with_a_reason(payload: bytes, reason: str) -> None:
    assert reason_of(payload) == reason


def test_python_side_cannot_build_an_invalid_command() -> None:
    with pytest.raises(ValueError, match="out_of_limits"):
        m.RobotCommand(header=m.Header(stamp_ns=0, seq=0, robot="A"), action=[9.0] * 17)


def test_state_and_env_validation() -> None:
    state = {"header": header(), "position": HOME, "velocity": HOME[:10], "holding": False}
    assert reason_of(msgspec.msgpack.encode(state), m.RobotState) == "wrong_size"
    env = {
        "header": header("env"),
        "task": "tablecloth",
        "object_pose": [],
        "cloth_vertices": [0.0] * 9,
        "cloth_shape": [2, 2],
        "grasps": [],
    }
    assert reason_of(msgspec.msgpack.encode(env), m.EnvState) == "wrong_size"


def test_camera_frame_validation() -> None:
    frame = {"header": header("env"), "camera": "top", "encoding": "bmp", "width": 4, "height": 4, "data": b"x"}
    assert reason_of(msgspec.msgpack.encode(frame), m.CameraFrame) == "invalid"
    frame["encoding"] = "jpeg"
    frame["data"] = b""
    assert reason_of(msgspec.msgpack.encode(frame), m.CameraFrame) == "wrong_size"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_random_bytes_never_crash_the_decoder(payload: bytes) -> None:
    try:
        Decoder(m.RobotCommand).decode(payload)
    except Rejected as rejection:
        assert rejection.reason in codec.REASONS


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0, max_size=20))
def test_decoded_commands_are_always_finite_and_within_limits(values: list[float]) -> None:
    try:
        cmd = Decoder(m.RobotCommand).decode(raw_command(values))
    except Rejected:
        return
    assert len(cmd.action) == 17
    for value, dim in zip(cmd.action, layout.DIMS, strict=True):
        assert math.isfinite(value)
        assert dim.low - 1e-9 <= value <= dim.high + 1e-9


def test_rejection_stats_count_every_rejection_and_rate_limit_logs(caplog: pytest.LogCaptureFixture) -> None:
    stats = RejectionStats(log_interval_s=60.0)
    for _ in range(50):
        stats.record("k", Rejected("non_finite", "x"))
    stats.record("k", Rejected("wrong_size", "y"))
    assert stats.snapshot() == {"k": {"non_finite": 50, "wrong_size": 1}}
    assert stats.total() == 51
    assert sum("rejected message" in r.message for r in caplog.records) == 2  # one per reason


def test_topic_table_is_complete_and_reliable_where_it_must_be() -> None:
    assert t.COMMAND.key(robot="A") == "sai/v1/robot/A/command"
    assert t.CAMERA.wildcard() == "sai/v1/robot/*/camera/*"
    for name in ("state", "torques", "command", "executed", "env_state", "events", "status"):
        assert t.TOPICS[name].delivery is t.Delivery.RELIABLE
    assert t.TOPICS["camera"].delivery is t.Delivery.PREVIEW
    keys = [topic.pattern for topic in t.TOPICS.values()] + [q.pattern for q in t.QUERIES.values()]
    assert len(keys) == len(set(keys))


def test_protocol_package_imports_nothing_else_of_the_project() -> None:
    import ast
    import pathlib

    folder = pathlib.Path(t.__file__).parent
    for path in folder.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                assert node.module.split(".")[0] not in {
                    "server",
                    "web_panels",
                    "policies",
                    "datastore",
                } or node.module.startswith("server.protocol"), f"{path.name} imports {node.module}"
            if isinstance(node, ast.Import):
                for alias in node.names:
                    assert alias.name.split(".")[0] not in {"web_panels", "policies", "datastore"}


def test_protocol_doc_matches_the_code() -> None:
    """docs/protocol.md is what bridge writers read: every key, dim, limit and reason must be there."""
    import pathlib

    doc = (pathlib.Path(__file__).parents[1] / "docs" / "protocol.md").read_text()
    for topic in t.TOPICS.values():
        assert f"`{topic.pattern}`" in doc, topic.pattern
    for query in t.QUERIES.values():
        if query.name.startswith("operator_"):
            continue
        assert f"`{query.pattern}`" in doc, query.pattern
    assert "`sai/v1/console/{console}/api/{action}`" in doc
    for action in t.OPERATOR_ACTIONS:
        assert f"`{action}`" in doc, action
    for dim in layout.DIMS:
        assert f"| {dim.index} | `{dim.name}` | {dim.group} | {dim.unit} | {dim.low:g} | {dim.high:g} |" in doc
    for reason in codec.REASONS:
        assert f"| `{reason}` |" in doc, reason
    assert f"schema version {m.SCHEMA_VERSION}" in doc


def test_the_documented_zenoh_config_loads_and_is_what_a_node_builds() -> None:
    import json
    import pathlib
    import re

    import zenoh

    from server.protocol.bus import BusConfig

    doc = (pathlib.Path(__file__).parents[1] / "docs" / "protocol.md").read_text()
    (example,) = re.findall(r"```json5\n(.*?)```", doc, flags=re.S)
    documented = zenoh.Config.from_json5(example)
    built = BusConfig(connect=["tcp/127.0.0.1:7447"], shared_memory=True).to_zenoh()
    for key in ("mode", "listen/endpoints", "connect/endpoints", "scouting", "transport/link/tx/lease"):
        assert json.loads(documented.get_json(key)) == json.loads(built.get_json(key)), key


def _doc() -> str:
    import pathlib

    return (pathlib.Path(__file__).parents[1] / "docs" / "protocol.md").read_text()


def test_every_field_of_every_message_is_in_its_documented_paragraph() -> None:
    """A strict client written from the doc rejects unknown fields: the doc must list them all."""
    import inspect
    import re

    import msgspec

    doc = _doc()
    for name, cls in inspect.getmembers(m, inspect.isclass):
        if not (issubclass(cls, msgspec.Struct) and cls.__module__ == m.__name__ and not name.startswith("_")):
            continue
        found = re.search(rf"\*\*{name}\*\*(.*?)(\n\n|$)", doc, flags=re.S)
        text = found.group(1) if found else doc  # Header, Grasp, RobotHealth: in a table or a parent's text
        for field_name in cls.__struct_fields__:
            if field_name == "header":
                continue
            assert re.search(rf"`{field_name}\b", text), f"{name}.{field_name} is not documented"


def test_every_refusal_code_the_console_raises_is_documented() -> None:
    import pathlib
    import re

    root = pathlib.Path(__file__).parents[1]
    codes = {
        code
        for path in [*(root / "server").rglob("*.py"), *(root / "web_panels").rglob("*.py")]
        for code in re.findall(r'ControlError\(\s*"([a-z_]+)"', path.read_text())
    }
    assert len(codes) > 15
    section = _doc().split("### Operator API", 1)[1]
    for code in sorted(codes):
        assert f"`{code}`" in section, f"refusal code {code} is not in protocol.md section 9"
