"""Camera panel: the latest frame of every camera stream, refreshed a few times a second."""

from __future__ import annotations

import cv2
import numpy as np
import viser

from server.protocol import messages as m


class CameraPanel:
    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self._folder = server.gui.add_folder("All cameras", order=3, expand_by_default=False)
        self._images: dict[str, viser.GuiImageHandle] = {}
        self._shown_seq: dict[str, int] = {}

    def refresh(self, frames: dict[str, m.CameraFrame]) -> None:
        for key, frame in sorted(frames.items()):
            if frame.encoding != "jpeg" or self._shown_seq.get(key) == frame.header.seq:
                continue
            image = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                continue
            rgb = image[:, :, ::-1]
            if key not in self._images:
                label = f"{frame.header.robot}/{frame.camera}"
                with self._folder:
                    self._images[key] = self.server.gui.add_image(rgb, label=label, format="jpeg")
            else:
                self._images[key].image = rgb
            self._shown_seq[key] = frame.header.seq
