"""Recorded Linux input-event streams, written in the format `sai-console teleop --replay` plays."""

from __future__ import annotations

import json
from pathlib import Path


def write_event_recording(
    path: Path, device: str, absinfo: dict[str, list[int]], events: list[tuple[float, str, str, int]]
) -> Path:
    """A header naming the device and its absolute axes' ranges, then (t, type, code, value) per line."""
    lines = [json.dumps({"device": device, "absinfo": absinfo})]
    lines += [json.dumps({"t": t, "type": kind, "code": code, "value": value}) for t, kind, code, value in events]
    path.write_text("\n".join(lines) + "\n")
    return path
