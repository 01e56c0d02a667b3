"""The review app on a recorded episode: seeks by the chunk index, the plot cursor, and a real
browser scrubbing to a time and seeing that time's camera frame and plot."""

from __future__ import annotations

import base64
import contextlib
import csv
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import pytest

from datastore import channels as ch
from datastore.catalog import read_info
from datastore.labels import (
    AUTO,
    HUMAN,
    PARTNER_PAUSE,
    REVIEWER,
    EpisodeLabels,
    YieldLabel,
    labels_path,
    load_labels,
)
from datastore.recorder import EpisodeMeta, Recorder
from harness.browser import CHROMIUM, FLAGS
from harness.datasets import T0, TICK_NS
from harness.processes import free_port, run_in_world, wait_until
from policies.scripted import ScriptedPolicy
from server.eval.config import MetricsConfig
from server.eval.metrics_cli import run_metrics
from server.eval.proposals import ProposalBuilder, propose
from server.protocol import messages as m
from server.review.app import ReviewApp, slider_end
from server.review.config import ReviewConfig
from server.review.plot import CURSOR, LINE_COLORS, PlotView, TimelinePlot
from server.review.timeline import EpisodeTimeline
from server.sim.backend import describe_world, env_state_of
from server.sim.scenes import build_scene
from server.sim.world import SimWorld

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime

if TYPE_CHECKING:
    from playwright.sync_api import Page

TICKS = 150  # 3 s at 50 Hz
FRAME_NS = 100_000_000  # the top camera at 10 Hz, each frame a flat grey coding its time


def decode(data: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def shade(k: int) -> int:
    return 10 + 8 * k


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("review")
    build = build_scene("painting")
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    recorder = Recorder(root, model=describe_world(world, "sim", {}, T0))
    try:
        recorder.start_episode(EpisodeMeta(stage="stage3", task="painting", teleoperated="A"))
        for i in range(TICKS):
            stamp = T0 + i * TICK_NS
            for robot in "AB":
                position, velocity = world.robot_state(robot)
                header = m.Header(stamp_ns=stamp, seq=i, robot=robot)
                state = m.RobotState(
                    header=header, position=position.tolist(), velocity=velocity.tolist(), holding=False
                )
                recorder.record(ch.STATE.key(robot), state, stamp)
                action = position.copy()
                action[:3] = 0.0  # base velocities
                action[3] = 0.4 * np.sin(i / 20)  # the left waist sweeps: a curve to plot
                executed = m.ExecutedCommand(header=header, action=action.tolist(), command_seq=i, holding=False)
                recorder.record(ch.EXECUTED.key(robot), executed, stamp)
                mask = [30 <= i < 60] * 17  # a correction during ticks 30..59
                recorder.record(ch.MASK.key(robot), m.InterventionMask(header=header, mask=mask), stamp)
            recorder.record(ch.ENV_STATE.key(), env_state_of(world, stamp, i), stamp)
            if (i * TICK_NS) % FRAME_NS == 0:
                k = i * TICK_NS // FRAME_NS
                ok, jpeg = cv2.imencode(".jpg", np.full((60, 80, 3), shade(k), np.uint8))
                assert ok
                frame = m.CameraFrame(
                    header=m.Header(stamp_ns=stamp, seq=k, robot="env"),
                    camera="top",
                    encoding="jpeg",
                    width=80,
                    height=60,
                    data=jpeg.tobytes(),
                )
                recorder.record_frame(ch.CAMERA.key("env", "top"), frame, stamp)
            time.sleep(0.0005)
        event = m.Event(
            header=m.Header(stamp_ns=T0 + 100 * TICK_NS, seq=0, robot="env"),
            source="eval",
            kind="phase_checkpoint",
            detail={"name": "grasp"},
        )
        recorder.record_event(event, T0 + 100 * TICK_NS)
        path = recorder.stop_episode("success").path
    finally:
        recorder.close()
    return path


@pytest.fixture(scope="module")
def stage1_episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A successful Stage-1 painting demonstration in the simulator: scripted A with the compliant
    helper holding the other side (it never lets go). As in a console recording, each tick's
    environment state comes first and robot A's state a few milliseconds later."""
    root = tmp_path_factory.mktemp("stage1")
    build = build_scene("painting", human_for="B")
    world = SimWorld(build.xml, build.spec)
    world.reset(0)
    recorder = Recorder(root, model=describe_world(world, "sim", {}, T0))
    try:
        recorder.start_episode(EpisodeMeta(stage="stage1", task="painting", teleoperated="A", operator="Ada"))
        for tick in run_in_world(world, {"A": ScriptedPolicy("painting", "A")}, 14.0):
            stamp = T0 + tick * TICK_NS
            recorder.record(ch.ENV_STATE.key(), env_state_of(world, stamp, tick), stamp)
            position, velocity = world.robot_state("A")
            header = m.Header(stamp_ns=stamp + STATE_LAG_NS, seq=tick, robot="A")
            state = m.RobotState(header=header, position=position.tolist(), velocity=velocity.tolist(), holding=False)
            recorder.record(ch.STATE.key("A"), state, stamp + STATE_LAG_NS)
            action = np.clip(position, -1.9, 1.9)
            action[:3] = 0.0  # base velocities
            executed = m.ExecutedCommand(header=header, action=action.tolist(), command_seq=tick, holding=False)
            recorder.record(ch.EXECUTED.key("A"), executed, stamp + STATE_LAG_NS)
            recorder.record(ch.MASK.key("A"), m.InterventionMask(header=header, mask=[True] * 17), stamp + STATE_LAG_NS)
            if tick % 100 == 0:
                time.sleep(0.01)  # within the recorder's queues
        path = recorder.stop_episode("success").path
    finally:
        recorder.close()
    return path


STATE_LAG_NS = 7_000_000


def test_a_successful_stage1_demonstration_is_proposed_as_one(stage1_episode: Path) -> None:
    """The helper holds its side to the end: 'place' asks only that no robot still holds."""
    labels = propose(stage1_episode)
    assert [(c.name, c.reached, c.synced) for c in labels.checkpoints] == [
        (name, True, True) for name in ("grasp", "lift", "enter_path", "transport", "place")
    ]
    assert labels.outcome == "success"


def test_the_review_opens_with_every_robot_posed_and_a_slider_that_ends_on_a_step(stage1_episode: Path) -> None:
    with running_review(stage1_episode.parent.parent) as review:
        timeline = review.timeline
        assert timeline is not None
        first = timeline.seek(0.0)
        assert "A" in first.states, "robot A has no pose at the start (it was drawn at the world origin)"
        assert first.states["A"].header.seq == 0 and first.env is not None
        assert review.scene is not None
        end = review.time.max
        assert timeline.duration_s <= end < timeline.duration_s + 0.02
        assert round(end, 2) == end, f"the slider ends at {end}"
    assert slider_end(11.484786) == 11.5 and slider_end(3.0) == 3.0 and slider_end(0.0) == 0.02


def test_a_seek_returns_the_streams_at_that_time(episode: Path) -> None:
    timeline = EpisodeTimeline(episode)
    try:
        assert timeline.description is not None and timeline.description.task == "painting"
        assert set(timeline.robots) == {"A", "B"} and timeline.cameras == [ch.CAMERA.key("env", "top")]
        moment = timeline.seek(1.23)
        assert moment.states["A"].header.seq == round(1.23 / 0.02) or moment.states["A"].header.seq == 61
        level = decode(moment.frames[timeline.cameras[0]]).mean()
        assert abs(level - shade(12)) < 3, "the frame received at or before 1.23 s is frame 12"
        assert moment.env is not None and moment.env.task == "painting"
        assert [e.kind for e in timeline.events] == ["phase_checkpoint"]
        plot = TimelinePlot(timeline, PlotView("A", "left_arm"))
        # The waist's line is drawn thick while it was corrected (ticks 30..59), thin elsewhere.
        waist = np.all(plot.base == LINE_COLORS[0], axis=2)
        thickness = {t: int(waist[:, plot.x_of(t)].sum()) for t in (0.3, 0.9, 1.5)}
        assert thickness[0.9] >= 3 and thickness[0.3] <= 2 and thickness[1.5] <= 2, thickness
        image = plot.at(1.5)
        columns = np.flatnonzero((image == CURSOR).all(axis=2).any(axis=0))
        assert plot.x_of(1.5) in columns and len(columns) <= 3, "the cursor is drawn at 1.5 s"
    finally:
        timeline.close()


@contextlib.contextmanager
def running_review(dataset: Path) -> Iterator[ReviewApp]:
    review = ReviewApp(ReviewConfig(dataset=dataset, port=free_port()))
    review.start()
    try:
        yield review
    finally:
        review.close()


def test_the_timeline_pass_feeds_the_label_proposals(episode: Path) -> None:
    """The review app reads the file once: the proposals fed by the timeline's pass are the ones
    a pass of their own gives."""
    info = read_info(episode)
    builder = ProposalBuilder(info)
    timeline = EpisodeTimeline(episode, info, listeners=[builder])
    try:
        assert builder.labels() == propose(episode)
        assert [c.name for c in builder.labels().checkpoints][:2] == ["grasp", "lift"]
    finally:
        timeline.close()


@pytest.fixture
def app(episode: Path) -> Iterator[ReviewApp]:
    with running_review(episode.parent.parent) as review:
        yield review


@contextlib.contextmanager
def review_page(url: str) -> Iterator[Page]:
    """A real browser on the review app, once the first episode is shown."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(url)
            page.get_by_text("t = 0.00 s").wait_for(timeout=60_000)
            yield page
        finally:
            browser.close()


def type_time(page: Page, seconds: str) -> None:
    """Types a time into the box beside the time slider, as a reviewer does."""
    row = page.locator("div.mantine-Flex-root", has=page.get_by_text("Time (s)", exact=True)).last
    time_input = row.locator("input.mantine-NumberInput-input")
    time_input.fill(seconds)
    time_input.press("Enter")


def page_images(page) -> dict[str, np.ndarray]:
    """Every <img> in the control panel, decoded, by its alt/label order."""
    sources = page.evaluate(
        """async () => {
            const out = [];
            for (const img of document.querySelectorAll('img')) {
                const canvas = document.createElement('canvas');
                canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
                if (!canvas.width) continue;
                canvas.getContext('2d').drawImage(img, 0, 0);
                out.push(canvas.toDataURL('image/png'));
            }
            return out;
        }"""
    )
    images = {}
    for i, url in enumerate(sources):
        data = base64.b64decode(url.split(",", 1)[1])
        image = decode(data)[:, :, ::-1]
        images[f"{image.shape[1]}x{image.shape[0]}#{i}"] = image
    return images


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian chromium is not installed")
def test_scrubbing_in_the_browser_moves_the_frame_and_the_plot_to_the_chosen_time(app: ReviewApp) -> None:
    with review_page(app.url) as page:
        type_time(page, "2.35")
        page.get_by_text(re.compile(r"t = 2\.3[456] s")).wait_for(timeout=30_000)
        assert abs(float(app.time.value) - 2.35) < 0.021

        def shown() -> tuple[float | None, int | None]:
            camera, cursor = None, None
            for name, image in page_images(page).items():
                if name.startswith("80x60"):
                    camera = float(image.mean())
                elif (image == CURSOR).all(axis=2).any():
                    cursor = int(np.flatnonzero((image == CURSOR).all(axis=2).any(axis=0)).mean())
            return camera, cursor

        assert app.plot is not None
        expected_x = app.plot.x_of(2.35)

        def moved() -> bool:
            camera, cursor = shown()
            return (
                camera is not None
                and abs(camera - shade(23)) < 4  # frame 23 (2.3 s) is the latest at 2.35 s
                and cursor is not None
                and abs(cursor - expected_x) <= 2
            )

        assert wait_until(moved, 20.0, 0.3), shown()


def test_play_advances_the_cursor_until_paused(app: ReviewApp) -> None:
    app._toggle_play()
    assert wait_until(lambda: float(app.time.value) > 0.5, 10.0, 0.05), "playing moves the cursor"
    app._toggle_play()
    time.sleep(0.2)
    stopped = float(app.time.value)
    time.sleep(0.4)
    assert float(app.time.value) == stopped, "paused: the cursor stays"
    assert app.seeks > 10


def test_labels_saved_from_the_review_panel_live_beside_the_episode(app: ReviewApp, episode: Path) -> None:
    panel = app.labels
    assert [name for name, *_ in panel._checkpoints][:2] == ["grasp", "lift"]
    app.time.value = 1.5
    _, reached, synced, when = panel._checkpoints[0]
    panel._at_cursor(when, reached)
    synced.value = True
    panel.outcome.value = "failure"
    panel._save()
    saved = load_labels(episode)
    assert saved.outcome == "failure" and saved.checkpoints[0].time_s == pytest.approx(1.5)
    assert saved.checkpoints[0].reached and saved.checkpoints[0].synced and not saved.checkpoints[1].reached
    assert episode.exists() and "Saved" in panel.message.content


def copied_dataset(episode: Path, root: Path) -> Path:
    """A dataset of its own holding a copy of the episode (labels saved there touch nothing else)."""
    (root / "episodes").mkdir(parents=True)
    copy = root / "episodes" / episode.name
    shutil.copy(episode, copy)
    return copy


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian chromium is not installed")
def test_a_reviewer_marks_a_yield_opportunity_in_the_browser_and_the_metrics_count_it(
    episode: Path, tmp_path: Path
) -> None:
    copy = copied_dataset(episode, tmp_path / "set")
    with running_review(copy.parent.parent) as review, review_page(review.url) as page:
        type_time(page, "2.5")
        page.get_by_text("t = 2.50 s").wait_for(timeout=30_000)
        page.get_by_role("button", name="Mark yield opportunity at cursor").click()
        assert wait_until(lambda: len(review.labels._yields) == 1, 10.0), "the click reached the console"
        box = page.get_by_role("checkbox", name="Yield 1 (marked): A at 2.5 s correct", exact=True)
        box.click()
        assert wait_until(lambda: bool(review.labels._yields) and review.labels._yields[0][1].value, 10.0)
        page.get_by_role("button", name="Save labels").click()
        assert wait_until(lambda: labels_path(copy).exists(), 10.0), "saved beside the episode"
    saved = load_labels(copy).yields
    # From 2.5 s for the default 1.0 s, cut at the episode's end (its last tick is at 2.98 s).
    assert saved == [YieldLabel(1, "A", 2.5, 2.98, True, HUMAN, REVIEWER)]
    table = tmp_path / "table.csv"
    run_metrics(MetricsConfig(dataset=copy.parent.parent, stages=("stage3",), csv=table))
    with open(table) as stream:
        (counts,) = list(csv.DictReader(stream))
    assert (counts["opportunities"], counts["yielded"]) == ("1", "1"), "the mark is an opportunity, judged correct"


def test_a_marked_opportunity_can_be_removed_and_a_recorded_pause_cannot(app: ReviewApp) -> None:
    panel = app.labels
    app.time.value = 1.0
    panel.yielder.value = "B"
    panel.delay_s.value = 0.5
    first = panel.mark_opportunity()
    second = panel.mark_opportunity()
    assert first is not None and second is not None
    assert (first.opportunity, second.opportunity) == (1, 2) and (first.start_s, first.end_s) == (1.0, 1.5)
    assert first.robot == "B" and first.trigger == REVIEWER
    panel.remove_opportunity(1)
    assert [y.opportunity for y in panel.labels().yields] == [2]
    assert app.timeline is not None
    panel.show(app.timeline, EpisodeLabels(yields=[YieldLabel(1, "A", 0.5, 1.5, True, AUTO, PARTNER_PAUSE)]))
    assert len(panel._yield_handles[1]) == 1, "a recorded pause has no remove button"
    assert panel.labels().yields[0].trigger == PARTNER_PAUSE


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (YieldLabel(1, "A", 2.0, 1.0, True), "start_s <= end_s"),
        (YieldLabel(1, "C", 1.0, 2.0, True), "unknown robot"),
        (YieldLabel(1, "A", 1.0, 2.0, True, HUMAN, "hunch"), "unknown trigger"),
    ],
)
def test_bad_yield_labels_are_refused_with_a_reason(bad: YieldLabel, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        EpisodeLabels(yields=[bad])
    with pytest.raises(ValueError, match="distinct"):
        EpisodeLabels(yields=[YieldLabel(1, "A", 1.0, 2.0, True), YieldLabel(1, "B", 1.0, 2.0, True)])


def test_an_episode_that_breaks_after_listing_is_reported_not_fatal(episode: Path, tmp_path: Path) -> None:
    copy = copied_dataset(episode, tmp_path / "set")
    review = ReviewApp(ReviewConfig(dataset=copy.parent.parent, port=free_port()))
    try:
        assert review.timeline is not None, "the listed episode opened"
        copy.write_bytes(b"not an mcap file")
        review._open_selected()
        assert "Cannot open" in review.listing.content and review.timeline is None
    finally:
        review.close()
