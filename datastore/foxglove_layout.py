"""A Foxglove layout for SAI recordings (`sai-console data foxglove-layout`): the 3D scene of both
robots and the object (foxglove_scene.py), one robot's wrist cameras and the shared top camera,
its 17 applied actions and the 17 flags of who drove them (the intervention mask), and the
events. Import it in Foxglove (Layouts, Import from file) and open any episode with it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from server.protocol.layout import DIM_NAMES

from . import channels as ch

Node = str | dict[str, Any]


def _split(first: Node, second: Node, direction: str, percent: float) -> dict[str, Any]:
    return {"first": first, "second": second, "direction": direction, "splitPercentage": percent}


def _plot(title: str, topic: str, field: str) -> dict[str, Any]:
    paths = [
        {"value": f"{topic}.{field}[{dim}]", "enabled": True, "timestampMethod": "receiveTime", "label": name}
        for dim, name in enumerate(DIM_NAMES)
    ]
    return {"title": title, "paths": paths, "showLegend": True, "legendDisplay": "left", "xAxisVal": "timestamp"}


def foxglove_layout(robot: str = "A", wrist_cameras: tuple[str, str] = ("left_wrist", "right_wrist")) -> dict[str, Any]:
    images = {
        f"Image!{name}": {"imageMode": {"imageTopic": topic}}
        for name, topic in (
            ("top", ch.CAMERA.key("env", "top")),
            *((camera, ch.CAMERA.key(robot, camera)) for camera in wrist_cameras),
        )
    }
    panels: dict[str, dict[str, Any]] = {
        "3D!scene": {
            "followTf": ch.WORLD_FRAME,
            "followMode": "follow-none",
            "topics": {ch.GEOMETRY.key(): {"visible": True}, ch.CLOTH.key(): {"visible": True}},
            "cameraState": {"distance": 4.0, "phi": 55.0, "thetaOffset": 0.0, "targetOffset": [0, 0, 0.6]},
        },
        **images,
        "Plot!actions": _plot(f"Robot {robot}: applied action", ch.EXECUTED.key(robot), "action"),
        "Plot!mask": _plot(f"Robot {robot}: dims a person drove (1)", ch.MASK.key(robot), "mask"),
        "RawMessages!events": {"topicPath": ch.EVENTS.key(), "expansion": "all"},
    }
    top, left, right = images
    cameras = _split(top, _split(left, right, "row", 50), "column", 50)
    plots = _split("Plot!actions", "Plot!mask", "column", 50)
    layout = _split(
        _split("3D!scene", cameras, "row", 60), _split(plots, "RawMessages!events", "row", 70), "column", 65
    )
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": layout,
    }


def write_layout(out: Path, robot: str = "A") -> Path:
    out.write_text(json.dumps(foxglove_layout(robot), indent=2) + "\n")
    return out
