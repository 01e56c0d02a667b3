"""`sai-console export-scene`: write a built-in scene as MJCF + mapping JSON, the starting point
for pointing the simulator at your own model (`sai-console sim --mjcf X --mapping Y`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec

from .scenes import build_scene


@dataclass
class ExportSceneConfig:
    out: Path
    """Folder to write scene.xml and mapping.json into (created if missing)."""
    task: Literal["painting", "tablecloth"] = "painting"
    partner: Literal["robot", "human"] = "robot"


def export_scene(config: ExportSceneConfig) -> tuple[Path, Path]:
    build = build_scene(config.task, partner=config.partner == "human")
    config.out.mkdir(parents=True, exist_ok=True)
    xml_path = config.out / "scene.xml"
    mapping_path = config.out / "mapping.json"
    xml_path.write_text(build.xml)
    mapping_path.write_bytes(msgspec.json.format(msgspec.json.encode(build.spec), indent=2))
    print(f"wrote {xml_path} and {mapping_path}")
    return xml_path, mapping_path
