"""`sai-console export-scene`: write a built-in scene as MJCF + mapping JSON, the starting point
for pointing the simulator at your own model (`sai-console sim --mjcf X --mapping Y`)."""

from __future__ import annotations

from pathlib import Path

import msgspec

from .config import ExportSceneConfig
from .scenes import build_scene


def export_scene(config: ExportSceneConfig) -> tuple[Path, Path]:
    build = build_scene(config.task, human_for=config.human_for if config.partner == "human" else None)
    config.out.mkdir(parents=True, exist_ok=True)
    xml_path = config.out / "scene.xml"
    mapping_path = config.out / "mapping.json"
    xml_path.write_text(build.xml)
    mapping_path.write_bytes(msgspec.json.format(msgspec.json.encode(build.spec), indent=2))
    print(f"wrote {xml_path} and {mapping_path}")
    return xml_path, mapping_path
