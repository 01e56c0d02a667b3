"""The console core on its own: the control lock, routing, limits, e-stop (no bus, no GUI)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.console.core import ConsoleCore, ControlError
from server.console.limits import CommandLimiter
from server.protocol.layout import ACTION_DIM, BASE, LEFT_ARM


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def ready_core(token: str | None = None) -> tuple[ConsoleCore, Clock]:
    clock = Clock()
    core = ConsoleCore(token=token, clock=clock)
    for robot in ("A", "B"):
        core.robot_online(robot, True)
        core.update_state(robot, np.full(ACTION_DIM, 0.1))
    for client in ("alice", "bob"):
        core.client_connected(client, "api")
    assert [e.kind for e in core.drain_events()] == ["robot_online", "robot_online"]
    return core, clock


def test_one_holder_and_takeover_needs_force() -> None:
    core, _ = ready_core()
    core.take_control("alice", "A", "Alice")
    with pytest.raises(ControlError) as refused:
        core.take_control("bob", "A", "Bob")
    assert refused.value.code == "held" and "Alice" in str(refused.value)
    with pytest.raises(ControlError):
        core.take_control("bob", "B", "Bob")  # not both robots either
    core.take_control("bob", "A", "Bob", force=True)
    assert core.holder is not None and core.holder.operator == "Bob"
    kinds = [e.kind for e in core.drain_events()]
    assert kinds == ["control_taken", "control_forced", "control_taken"]


def test_takeover_starts_from_the_measured_pose_with_the_base_still() -> None:
    core, _ = ready_core()
    core.take_control("alice", "A", "Alice")
    command = core.tick()["A"]
    expected = np.full(ACTION_DIM, 0.1)
    expected[list(BASE)] = 0.0
    np.testing.assert_allclose(command, expected)


def test_nobody_holding_means_no_commands_and_release_sends_one_stop() -> None:
    core, _ = ready_core()
    assert core.tick() == {}
    core.take_control("alice", "A", "Alice")
    core.browser_nudge("alice", np.array([0.3, 0.0, 0.0]))
    moving = core.tick()["A"]
    for _ in range(9):
        moving = core.tick()["A"]
    assert moving[0] > 0.2
    core.release("alice")
    stop = core.tick()
    assert stop["A"][0] == 0.0 and np.allclose(stop["A"][3:], moving[3:])
    assert core.tick() == {}


def test_client_gone_releases_and_stops() -> None:
    core, _ = ready_core()
    core.take_control("alice", "A", "Alice")
    core.client_gone("alice")
    assert core.holder is None
    assert core.tick()["A"][0] == 0.0
    assert core.tick() == {}


def test_browser_nudges_expire_and_targets_persist() -> None:
    core, clock = ready_core()
    core.take_control("alice", "A", "Alice")
    core.browser_nudge("alice", np.array([0.2, 0.0, 0.0]), duration_s=0.3)
    core.browser_targets("alice", [LEFT_ARM[0]], np.array([0.3]))
    command = core.tick()["A"]
    for _ in range(10):
        clock.now += 0.02
        command = core.tick()["A"]
    assert command[0] == pytest.approx(0.2) and command[LEFT_ARM[0]] == pytest.approx(0.3)
    for _ in range(20):  # 0.4 s later the nudge has expired; the base ramps down to zero
        clock.now += 0.02
        command = core.tick()["A"]
    assert command[0] == 0.0 and command[LEFT_ARM[0]] == pytest.approx(0.3)
    with pytest.raises(ValueError):
        core.browser_targets("alice", [0], np.array([0.5]))
    with pytest.raises(ControlError):
        core.browser_nudge("bob", np.array([0.2, 0.0, 0.0]))  # only the holder steers


def test_a_silent_bus_device_leaves_the_robot_stopped() -> None:
    core, clock = ready_core()
    core.take_control("alice", "A", "Alice")
    core.select_source("alice", "bus:rig")
    action = np.full(ACTION_DIM, 0.1)
    action[0] = 0.1
    speeds = []
    for _ in range(5):
        clock.now += 0.02
        core.offer_device_command("rig", "A", action)
        speeds.append(core.tick()["A"][0])
    assert speeds == pytest.approx([0.05, 0.1, 0.1, 0.1, 0.1])  # ramps at the step limit
    assert core.input_fresh()
    clock.now += 0.25  # silent for more than 200 ms
    assert core.tick()["A"][0] == pytest.approx(0.05)  # ramping down at the step limit
    assert core.tick()["A"][0] == 0.0
    assert not core.input_fresh()


def test_commands_beyond_limits_are_clamped_and_counted() -> None:
    core, _ = ready_core()
    core.take_control("alice", "A", "Alice")
    core.select_source("alice", "bus:rig")
    wild = np.full(ACTION_DIM, 0.1)
    wild[LEFT_ARM[0]] = 2.9  # far from the current 0.1 rad: one tick may move 0.05 rad
    core.offer_device_command("rig", "A", wild)
    command = core.tick()["A"]
    assert command[LEFT_ARM[0]] == pytest.approx(0.15)
    assert core.limiter.clamp_counts()["left_waist"] == 1
    nan = wild.copy()
    nan[4] = np.nan
    np.testing.assert_allclose(CommandLimiter().apply(nan, command)[4], command[4])


def test_estop_holds_both_latches_and_a_reset_alone_restarts_nothing() -> None:
    core, clock = ready_core()
    core.take_control("alice", "A", "Alice")
    core.select_source("alice", "bus:rig")
    moving = np.full(ACTION_DIM, 0.1)
    moving[0] = 0.05
    core.offer_device_command("rig", "A", moving)
    core.tick()
    core.estop_all("bob")
    assert core.holder is None, "the holder loses control at the stop"
    out = core.tick()
    assert set(out) == {"A"} and out["A"][0] == 0.0  # B had no command yet: nothing to stop
    with pytest.raises(ControlError) as refused:
        core.take_control("alice", "A", "Alice")
    assert refused.value.code == "estopped"
    core.reset_estop("alice", operator="Alice")
    for _ in range(5):
        clock.now += 0.02
        core.offer_device_command("rig", "A", moving)  # the device never stopped publishing
        assert core.tick() == {}, "a reset by itself restarts no motion"
    kinds = [(e.kind, e.detail.get("reason", e.detail.get("operator", ""))) for e in core.drain_events()]
    assert kinds[-3:] == [("estop", "operator"), ("control_released", "estop"), ("estop_reset", "Alice")]
    core.take_control("alice", "A", "Alice")  # a fresh, deliberate take starts on the browser, still
    assert core.tick()["A"][0] == 0.0


def test_resetting_the_estop_needs_the_token_where_one_is_required() -> None:
    core, _ = ready_core(token="s3cret")
    core.estop_all("bob")
    with pytest.raises(ControlError) as refused:
        core.reset_estop("alice")
    assert refused.value.code == "bad_token" and core.estop
    with pytest.raises(ControlError) as refused:
        core.reset_estop("stranger", token="s3cret")
    assert refused.value.code == "unknown_client" and core.estop
    core.reset_estop("alice", token="s3cret")
    assert not core.estop


def test_a_client_guessing_the_token_is_refused_unchecked_for_a_while_and_others_are_not() -> None:
    core, clock = ready_core(token="s3cret")
    for second in range(5):
        clock.now = float(second)
        with pytest.raises(ControlError, match=r"^bad_token"):
            core.take_control("alice", "A", "Alice", token=f"guess-{second}")
    clock.now = 9.9  # the right token now is refused unchecked: the first failure is still in the 10 s window
    with pytest.raises(ControlError, match=r"^rate_limited: 5 wrong tokens from 'alice': try again in 0\.1 s"):
        core.take_control("alice", "A", "Alice", token="s3cret")
    core.reset_estop("bob", token="s3cret")  # somebody else's guessing locks nobody else out
    clock.now = 10.0  # the first failure has left the window: one more try
    core.take_control("alice", "A", "Alice", token="s3cret")
    assert (core.access.bad_tokens, core.access.rate_limited) == (5, 1)


def test_token_required_off_loopback() -> None:
    core, _ = ready_core(token="s3cret")
    with pytest.raises(ControlError) as refused:
        core.take_control("alice", "A", "Alice")
    assert refused.value.code == "bad_token"
    core.take_control("alice", "A", "Alice", token="s3cret")


def test_an_offline_robot_cannot_be_taken_and_going_offline_releases() -> None:
    core, _ = ready_core()
    core.robot_online("B", False)
    with pytest.raises(ControlError) as refused:
        core.take_control("alice", "B", "Alice")
    assert refused.value.code == "robot_offline"
    core.take_control("alice", "A", "Alice")
    core.robot_online("A", False)
    assert core.holder is None


ACTIONS = st.lists(
    st.tuples(
        st.sampled_from(["take", "force", "release", "gone", "connect", "estop", "reset", "tick"]),
        st.sampled_from(["c0", "c1", "c2"]),
        st.sampled_from(["A", "B"]),
    ),
    max_size=60,
)


@settings(max_examples=300, deadline=None)
@given(ACTIONS)
def test_no_interleaving_ever_finds_two_holders_or_a_gone_holder(steps: list[tuple[str, str, str]]) -> None:
    core, _ = ready_core()
    connected = {"c0", "c1", "c2"}
    for client in connected:
        core.client_connected(client, "browser")
    for action, client, robot in steps:
        try:
            if action in ("take", "force"):
                core.take_control(client, robot, client.upper(), force=action == "force")
            elif action == "release":
                core.release(client)
            elif action == "gone":
                core.client_gone(client)
                connected.discard(client)
            elif action == "connect":
                core.client_connected(client, "browser")
                connected.add(client)
            elif action == "estop":
                core.estop_all(client)
            elif action == "reset":
                core.reset_estop(client)
            else:
                out = core.tick()
                assert len([r for r in out if core.holder and r == core.holder.robot]) <= 1
                if core.estop:
                    assert all(cmd[0] == 0.0 for cmd in out.values())
        except ControlError:
            pass
        holder = core.holder
        assert holder is None or holder.client in connected, "a gone client still holds control"
        # One holder slot by construction; check nobody else believes they hold it.
        holders = [c for c in connected if holder is not None and holder.client == c]
        assert len(holders) <= 1


def test_a_new_holder_starts_on_the_browser_source() -> None:
    core, _ = ready_core()
    core.take_control("alice", "A", "Alice")
    core.select_source("alice", "bus:rig")
    core.release("alice")
    core.take_control("bob", "A", "Bob")
    assert core.source == "browser", "Alice's device must not drive Bob's robot"


def test_a_deployed_policy_drives_its_robot_through_the_limits_and_stops_when_silent() -> None:
    core, clock = ready_core()
    core.run_policy("alice", "B", "pi_b")
    start = core.tick()["B"]  # from the measured pose, base still: no jump
    expected = np.full(ACTION_DIM, 0.1)
    expected[list(BASE)] = 0.0
    np.testing.assert_allclose(start, expected)
    proposal = expected.copy()
    proposal[0] = 0.3  # a base step well past the per-tick clamp
    proposal[LEFT_ARM[0]] = 0.12
    assert not core.offer_policy_action("someone_else", "B", proposal), "only the deployed node counts"
    assert core.offer_policy_action("pi_b", "B", proposal)
    ticked = core.tick_detailed()["B"]
    assert ticked.action[0] == pytest.approx(0.05) and ticked.action[LEFT_ARM[0]] == pytest.approx(0.12)
    assert not ticked.human_dims.any() and ticked.operator is None
    clock.now += 0.25  # the node falls silent: the base ramps down, the arms stay
    assert core.tick()["B"][0] == pytest.approx(0.0)
    assert "A" not in core.tick(), "robot A is nobody's"


def test_a_silent_policy_is_said_to_be_silent_and_a_vanished_node_is_undeployed() -> None:
    core, clock = ready_core()
    core.run_policy("alice", "B", "pi_b")
    core.offer_policy_action("pi_b", "B", np.full(ACTION_DIM, 0.1))
    core.tick()
    core.drain_events()
    clock.now += 0.25  # past the 200 ms input timeout: B holds, and the recording says why
    core.tick()
    (silent,) = core.drain_events()
    assert (silent.kind, silent.detail) == ("policy_silent", {"robot": "B", "policy": "pi_b"})
    core.tick()
    assert not core.drain_events(), "said once"
    core.offer_policy_action("pi_b", "B", np.full(ACTION_DIM, 0.1))
    core.tick()
    assert [e.kind for e in core.drain_events()] == ["policy_resumed"]
    core.policy_gone("someone_else")
    assert core.policies, "another node leaving undeploys nothing"
    core.policy_gone("pi_b")
    (stopped,) = core.drain_events()
    assert (stopped.kind, stopped.detail["reason"]) == ("policy_stopped", "policy_gone") and not core.policies
    assert core.tick()["B"][0] == 0.0, "one stop, then it holds"


def test_policies_yield_to_people_and_to_the_estop() -> None:
    core, _ = ready_core()
    core.take_control("alice", "A", "Alice")
    with pytest.raises(ControlError) as refused:
        core.run_policy("bob", "A", "pi_a")
    assert refused.value.code == "held"
    core.run_policy("bob", "B", "pi_b")
    core.take_control("alice", "B", "Alice")  # the person intervenes on B: the policy stays deployed
    assert set(core.policies) == {"B"}
    kinds = [e.kind for e in core.drain_events()]
    assert kinds == ["control_taken", "policy_started", "intervention_started", "control_taken"]
    core.release("alice")
    assert [e.kind for e in core.drain_events()] == ["intervention_ended", "control_released"]
    core.tick()
    core.estop_all("bob")
    stop = core.tick()
    assert stop["B"][list(BASE)].tolist() == [0.0, 0.0, 0.0]  # (and A's last command is stopped too)
    assert core.tick() == {}, "latched: nothing runs"
    assert core.policies == {} and [e.detail["reason"] for e in core.drain_events() if e.kind == "policy_stopped"] == [
        "estop"
    ]
    with pytest.raises(ControlError) as refused:
        core.run_policy("bob", "B", "pi_b")
    assert refused.value.code == "estopped"
    core.reset_estop("bob")
    core.offer_policy_action("pi_b", "B", np.full(ACTION_DIM, 0.1))
    assert core.tick() == {}, "a reset does not redeploy the policy"
    core.run_policy("bob", "B", "pi_b")
    assert "B" in core.tick(), "deployed again, from the measured pose"
    with pytest.raises(ControlError) as refused:
        core.stop_policy("bob", "A")
    assert refused.value.code == "no_policy"
    token_core, _ = ready_core(token="s3cret")
    with pytest.raises(ControlError) as refused:
        token_core.run_policy("alice", "B", "pi_b")
    assert refused.value.code == "bad_token"


def test_an_intervention_mixes_the_chosen_dims_and_hands_back_without_a_jump() -> None:
    core, clock = ready_core()
    core.run_policy("bob", "A", "pi_a")
    policy = np.full(ACTION_DIM, 0.1)
    policy[list(BASE)] = [0.04, 0.0, 0.0]
    core.offer_policy_action("pi_a", "A", policy)
    running = core.tick()["A"]
    core.take_control("alice", "A", "Alice")
    core.select_source("alice", "bus:rig")
    core.set_correction("alice", list(BASE))  # stop the base, keep the policy's arms
    operator = policy.copy()
    operator[list(BASE)] = 0.0
    operator[LEFT_ARM[0]] = 0.4  # the person's arm input is not used: the arms stay the policy's
    ticked = core.tick_detailed()["A"]  # the takeover tick: from the running command, within the clamp
    assert np.abs(ticked.action - running).max() <= 0.1 + 1e-9
    running = ticked.action
    for _ in range(5):
        clock.now += 0.02
        core.offer_device_command("rig", "A", operator)
        core.offer_policy_action("pi_a", "A", policy)
        ticked = core.tick_detailed()["A"]
        assert np.abs(ticked.action - running).max() <= 0.1 + 1e-9, "no jump beyond the per-step limit"
        running = ticked.action
    assert ticked.human_dims.tolist() == [d in BASE for d in range(ACTION_DIM)]
    np.testing.assert_allclose(ticked.action[list(BASE)], 0.0)
    np.testing.assert_allclose(ticked.action[3:], policy[3:])  # unselected dims: the policy's
    with pytest.raises(ControlError):
        core.set_correction("alice", [99])
    core.release("alice")  # hand back: the policy drives again, from where the person left it
    clock.now += 0.02
    core.offer_policy_action("pi_a", "A", policy)
    back = core.tick_detailed()["A"]
    assert not back.human_dims.any() and back.action[0] == pytest.approx(0.04)


def test_taking_control_with_a_correction_corrects_only_those_dims_from_the_first_tick() -> None:
    core, _ = ready_core()
    core.run_policy("bob", "A", "pi_a")
    core.offer_policy_action("pi_a", "A", np.full(ACTION_DIM, 0.1))
    core.tick()
    with pytest.raises(ControlError) as refused:
        core.take_control("alice", "A", "Alice", correction=[99])
    assert refused.value.code == "invalid" and core.holder is None, "a bad correction takes nothing"
    core.take_control("alice", "A", "Alice", correction=list(BASE))
    first = core.tick_detailed()["A"]
    assert first.human_dims.tolist() == [d in BASE for d in range(ACTION_DIM)], "never all dims, not even once"
    (started,) = [e for e in core.drain_events() if e.kind == "intervention_started"]
    assert started.detail["dims"] == "0,1,2", "the event names the dims corrected"


def test_a_partner_pause_holds_for_its_duration_and_is_reported() -> None:
    core, clock = ready_core()
    core.run_policy("bob", "B", "pi_b")
    moving = np.full(ACTION_DIM, 0.1)
    moving[0] = 0.05
    core.offer_policy_action("pi_b", "B", moving)
    core.tick()
    core.pause("alice", "B", 1.0)
    held_ticks = 0
    for _ in range(60):
        clock.now += 0.02
        core.offer_policy_action("pi_b", "B", moving)
        action = core.tick()["B"]
        if action[0] == 0.0:
            held_ticks += 1
    assert held_ticks == 50 - 1 or held_ticks == 50, held_ticks  # 1.0 s at 50 Hz, +- one tick
    events = {e.kind: e.detail for e in core.drain_events()}
    assert events["pause_ended"]["planned_s"] == "1.000"
    assert abs(float(events["pause_ended"]["actual_s"]) - 1.0) <= 0.02
    with pytest.raises(ControlError):
        core.pause("alice", "B", 0.0)
    core.pause("alice", "A")  # until resumed
    core.resume("alice", "A")
    with pytest.raises(ControlError):
        core.resume("alice", "A")


def test_the_stage_decides_who_is_teleoperated_and_an_override_is_never_a_label() -> None:
    core, _ = ready_core()
    core.take_control("alice", "B", "Alice")  # no stage yet: free driving
    with pytest.raises(ControlError) as refused:
        core.set_stage("alice", "stage1")
    assert refused.value.code == "held", "stage 1 does not teleoperate B: release it first"
    core.set_stage("alice", "stage2")
    assert core.stage is not None and core.stage.teleoperated == "B" and core.missing_policies() == ["A"]
    assert core.tick_detailed()["B"].label, "B's commands are stage 2's labels"
    core.release("alice")
    with pytest.raises(ControlError) as refused:
        core.set_stage("alice", "stage9")
    assert refused.value.code == "invalid" and "stage1" in str(refused.value)
    core.run_policy("bob", "A", "pi_a")
    core.run_policy("bob", "B", "pi_b")
    core.set_stage("bob", "stage3")
    assert core.missing_policies() == []
    with pytest.raises(ControlError) as refused:
        core.take_control("alice", "B", "Alice")
    assert refused.value.code == "not_teleoperated" and "safety override" in str(refused.value)
    core.take_control("alice", "B", "Alice", override=True)
    assert core.holder is not None and core.holder.override
    ticked = core.tick_detailed()["B"]
    assert ticked.human_dims.all() and not ticked.label, "a safety override on B is not a training label"
    core.release("alice")
    core.take_control("alice", "A", "Alice")  # the intervention stage 3 is for: a label
    assert core.holder is not None and not core.holder.override
    assert core.tick_detailed()["A"].label
    kinds = [e.kind for e in core.drain_events()]
    assert kinds.count("stage_selected") == 2 and kinds.count("safety_override") == 1


def test_stage1_may_teleoperate_b_and_no_other_stage_lets_the_robot_be_chosen() -> None:
    core, _ = ready_core()
    rules = core.set_stage("alice", "stage1", "B")
    assert (rules.teleoperated, rules.title) == ("B", "Stage 1 (bootstrap B)")
    assert [e.detail for e in core.drain_events() if e.kind == "stage_selected"][-1]["teleoperated"] == "B"
    with pytest.raises(ControlError) as refused:
        core.take_control("alice", "A", "Alice")
    assert refused.value.code == "not_teleoperated"
    core.take_control("alice", "B", "Alice")
    assert core.tick_detailed()["B"].label, "B's commands are stage 1's labels"
    core.release("alice")
    with pytest.raises(ControlError) as refused:
        core.set_stage("alice", "stage2", "A")
    assert refused.value.code == "invalid" and "cannot be A" in str(refused.value)
    assert core.set_stage("alice", "stage1").teleoperated == "A", "the default stays A"


def test_a_robot_the_compliant_partner_replaces_needs_no_policy() -> None:
    """Evaluating pi_A(1) alone with the simulator's partner in B's place: B is not on the bus,
    so eval needs A's policy only; once B is back it needs B's too."""
    core, _ = ready_core()
    core.robot_online("B", False)
    core.set_stage("alice", "eval")
    assert core.missing_policies() == ["A"]
    core.run_policy("bob", "A", "pi_a")
    assert core.missing_policies() == []
    core.robot_online("B", True)
    assert core.missing_policies() == ["B"]
