"""The operator's first screen's cameras: the shared top camera and the held robot's two wrist
cameras side by side at the top of the side panel, above every control, updated as frames come
(the console's 30 Hz scene loop) rather than with the panels (3 Hz). Nobody holding, it shows
robot A's. The frames go to the page as they came (JPEG, base64 in the image's data URL)."""

from __future__ import annotations

import base64
import html

import viser

from server.protocol import messages as m

TOP = ("env", "top")
WRISTS = ("left_wrist", "right_wrist")


class CameraStrip:
    def __init__(self, server: viser.ViserServer, order: float = -0.5) -> None:
        self._shown: tuple[tuple[str, int], ...] = ()
        self.html = server.gui.add_html(self._render([(f"{r}/{c}", None) for r, c in self._wanted("A")]), order=order)

    @staticmethod
    def _wanted(robot: str) -> list[tuple[str, str]]:
        return [TOP, *((robot, camera) for camera in WRISTS)]

    def refresh(self, frames: dict[str, m.CameraFrame], robot: str) -> bool:
        """Show `robot`'s wrist cameras and the top camera's latest frames; True if any changed."""
        latest = {(f.header.robot, f.camera): f for f in frames.values() if f.encoding == "jpeg"}
        shown = [(f"{r}/{c}", latest.get((r, c))) for r, c in self._wanted(robot)]
        key = tuple((name, frame.header.seq if frame else -1) for name, frame in shown)
        if key == self._shown:
            return False
        self._shown = key
        self.html.content = self._render(shown)
        return True

    @staticmethod
    def _render(shown: list[tuple[str, m.CameraFrame | None]]) -> str:
        cells = []
        for name, frame in shown:
            label = html.escape(name)
            if frame is None:
                picture = f'<div data-camera="{label}" style="aspect-ratio:4/3;background:#333;color:#bbb;'
                picture += 'font-size:11px;display:flex;align-items:center;justify-content:center">no frame</div>'
            else:
                data = base64.b64encode(frame.data).decode()
                picture = f'<img data-camera="{label}" alt="{label}" src="data:image/jpeg;base64,{data}" '
                picture += 'style="width:100%;display:block;border-radius:3px"/>'
            caption = f'<div style="font-size:11px;text-align:center;opacity:0.8">{label}</div>'
            cells.append(f'<div style="flex:1;min-width:0">{picture}{caption}</div>')
        return f'<div style="display:flex;gap:4px;width:100%">{"".join(cells)}</div>'
