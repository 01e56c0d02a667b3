"""`sai-console review DATASET`: a viser app to list and filter episodes, play and scrub one
(robots and object replayed in 3D, camera frames and the action plot at the cursor, events),
and label it."""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import viser

from datastore import channels as ch
from datastore.catalog import DatasetError, EpisodeInfo, list_episodes, read_info
from datastore.labels import load_labels, merge
from server.eval.proposals import ProposalBuilder
from server.protocol.layout import GROUP_NAMES
from web_panels.scene_view import ConsoleScene

from .config import ReviewConfig
from .labels_panel import LabelsPanel
from .plot import PlotView, TimelinePlot, event_lines
from .timeline import EpisodeTimeline

log = logging.getLogger("sai.review")
ANY = "all"
NONE: str = "(none)"
PLAY_HZ = 20.0
SLIDER_STEP_S = 0.02


def slider_end(duration_s: float) -> float:
    """The time slider's end: the duration rounded up to the slider's step, so that its label
    reads like every other position (11.50, not 11.484786) and the last tick can be reached."""
    return round(max(1, math.ceil(round(duration_s / SLIDER_STEP_S, 6))) * SLIDER_STEP_S, 2)


def episode_title(info: EpisodeInfo) -> str:
    return f"{info.index:06d} · {info.stage} · {info.task} · {info.outcome} · {info.duration_s:.1f} s"


class ReviewApp:
    def __init__(self, config: ReviewConfig) -> None:
        self.config = config
        self.infos, problems = list_episodes(Path(config.dataset))
        for problem in problems:
            log.warning("skipped %s", problem)
        self.server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
        self.server.gui.configure_theme(control_width="large")
        self.timeline: EpisodeTimeline | None = None
        self.plot: TimelinePlot | None = None
        self.scene: ConsoleScene | None = None
        self._scene_mjcf = ""
        self._lock = threading.RLock()
        self._playing = threading.Event()
        self._stop = threading.Event()
        self.seeks = 0
        gui = self.server.gui
        with gui.add_folder("Episodes", order=0):
            self.stage = gui.add_dropdown("Stage", options=[ANY, *ch.STAGES], initial_value=ANY)
            self.task = gui.add_dropdown(
                "Task", options=[ANY, *sorted({i.task for i in self.infos})], initial_value=ANY
            )
            self.outcome = gui.add_dropdown("Outcome", options=[ANY, *ch.OUTCOMES], initial_value=ANY)
            self.role = gui.add_dropdown("Teleoperated", options=[ANY, "A", "B", "none"], initial_value=ANY)
            self.episode = gui.add_dropdown("Episode", options=[str(NONE)], initial_value=str(NONE))
            self.listing = gui.add_markdown("")
        with gui.add_folder("Playback", order=1):
            self.time = gui.add_slider("Time (s)", min=0.0, max=1.0, step=SLIDER_STEP_S, initial_value=0.0)
            self.play = gui.add_button("Play / pause")
            self.clock = gui.add_markdown("No episode open.")
            self.plot_robot = gui.add_dropdown("Plot robot", options=["A", "B"], initial_value="A")
            self.plot_group = gui.add_dropdown("Plot dims", options=list(GROUP_NAMES), initial_value="left_arm")
            self.plot_image = gui.add_image(np.full((24, 64, 3), 255, np.uint8), label="Actions", format="png")
            self.events = gui.add_markdown("")
        self.camera_images: dict[str, viser.GuiImageHandle] = {}
        self.cameras_folder = gui.add_folder("Camera frames", order=2)
        self.labels = LabelsPanel(self.server, lambda: float(self.time.value))
        for dropdown in (self.stage, self.task, self.outcome, self.role):
            dropdown.on_update(lambda _event: self._refilter())
        self.episode.on_update(lambda _event: self._open_selected())
        self.time.on_update(lambda _event: self.show(float(self.time.value)))
        self.play.on_click(lambda _event: self._toggle_play())
        for dropdown in (self.plot_robot, self.plot_group):
            dropdown.on_update(lambda _event: self._replot())
        self._refilter()

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.server.get_port()}"

    # ------------------------------------------------------------------ selection
    def matching(self) -> list[EpisodeInfo]:
        def keep(info: EpisodeInfo) -> bool:
            role = info.teleoperated or "none"
            return (
                self.stage.value in (ANY, info.stage)
                and self.task.value in (ANY, info.task)
                and self.outcome.value in (ANY, info.outcome)
                and self.role.value in (ANY, role)
            )

        return [info for info in self.infos if keep(info)]

    def _refilter(self) -> None:
        shown = self.matching()
        options = [episode_title(info) for info in shown] or [NONE]
        self.episode.options = options
        self.listing.content = f"{len(shown)} of {len(self.infos)} episodes match."
        if self.timeline is None and shown:
            self.episode.value = options[0]
            self._open_selected()

    def _open_selected(self) -> None:
        for info in self.infos:
            if episode_title(info) == self.episode.value:
                matching = self.listing.content
                try:
                    # One pass over the file before anything shows: seconds for a long episode.
                    size_mb = info.path.stat().st_size / 1e6
                    self.listing.content = f"Opening `{info.path.name}` ({size_mb:.0f} MB) ..."
                    self.open(info.path)
                    self.listing.content = matching
                except (DatasetError, ValueError, OSError) as error:  # a broken file: say so, keep running
                    log.warning("cannot open %s: %s", info.path, error)
                    self.listing.content = f"**Cannot open** `{info.path.name}`: {error}"
                return

    def open(self, path: Path) -> None:
        with self._lock:
            self._playing.clear()
            if self.timeline is not None:
                self.timeline.close()
                self.timeline = None  # nothing is shown from a closed file, even if the next one fails to open
            info = read_info(path)
            proposals = ProposalBuilder(info)  # fed by the timeline's own pass over the file
            timeline = self.timeline = EpisodeTimeline(path, info, listeners=[proposals])
            description = timeline.description
            if description is not None and description.mjcf != self._scene_mjcf:
                self.server.scene.reset()
                self.scene = ConsoleScene(self.server, description)
                self._scene_mjcf = description.mjcf
            self.time.max = slider_end(timeline.duration_s)
            self.time.value = 0.0
            self.labels.show(timeline, merge(proposals.labels(), load_labels(path)))
            self._replot()
            self.show(0.0)

    def _replot(self) -> None:
        with self._lock:
            if self.timeline is None:
                return
            self.plot = TimelinePlot(self.timeline, PlotView(self.plot_robot.value, self.plot_group.value))
            self.show(float(self.time.value))

    # ------------------------------------------------------------------ the cursor
    def show(self, t_s: float) -> None:
        """Everything at `t_s`: the 3D scene, camera frames, plot cursor, events, the clock."""
        with self._lock:
            timeline = self.timeline
            if timeline is None:
                return
            moment = timeline.seek(t_s)
            self.seeks += 1
            with self.server.atomic():
                if self.scene is not None:
                    self.scene.update(moment.states, moment.env)
                for topic, jpeg in moment.frames.items():
                    self._camera(topic, jpeg)
                if self.plot is not None:
                    self.plot_image.image = self.plot.at(t_s)
                lines = event_lines(timeline.events, timeline.start_ns, t_s)
                self.events.content = "\n".join(f"- `{line}`" for line in lines[-6:]) or "No events in the last 5 s."
                self.clock.content = (
                    f"**t = {t_s:.2f} s** of {timeline.duration_s:.2f} s · {episode_title(timeline.info)}"
                )

    def _camera(self, topic: str, jpeg: bytes) -> None:
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            return
        rgb = image[:, :, ::-1]
        handle = self.camera_images.get(topic)
        if handle is None:
            with self.cameras_folder:
                label = topic.removeprefix("/robot/").replace("/camera/", "/")
                self.camera_images[topic] = self.server.gui.add_image(rgb, label=label, format="jpeg")
        else:
            handle.image = rgb

    def _toggle_play(self) -> None:
        if self._playing.is_set():
            self._playing.clear()
        else:
            self._playing.set()

    def _play_loop(self) -> None:
        period = 1.0 / PLAY_HZ
        while not self._stop.is_set():
            if self._playing.wait(0.2) and self.timeline is not None:
                t = float(self.time.value) + period
                if t >= self.timeline.duration_s:
                    self._playing.clear()
                    t = self.timeline.duration_s
                self.time.value = round(t, 2)  # on_update shows it
                time.sleep(period)

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        threading.Thread(target=self._play_loop, name="review-play", daemon=True).start()

    def run(self) -> None:
        self.start()
        print(f"review: open {self.url} ({len(self.infos)} episodes)", flush=True)
        deadline = time.monotonic() + self.config.duration_s if self.config.duration_s > 0 else float("inf")
        try:
            while time.monotonic() < deadline and not self._stop.is_set():
                self._stop.wait(0.2)
        finally:
            self.close()

    def close(self) -> None:
        self._stop.set()
        if self.timeline is not None:
            self.timeline.close()
        self.server.stop()
