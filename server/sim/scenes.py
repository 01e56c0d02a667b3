"""Procedural task scenes: two robots (or one robot and the Stage-1 partner), a table, the object.

Geometry is derived from the robot's forward kinematics, so the object's grasp points sit
exactly under the grippers' reach: robot A stands at -x facing +x, robot B at +x facing -x.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco

from server.protocol.layout import ARM_JOINTS, GRASP_ARM, LEFT_GRIPPER, RIGHT_GRIPPER

from . import robot_mjcf as rm
from .scene_spec import ClothSpec, GraspSlot, GripperSpec, PartnerSpec, RobotSpec, SceneSpec

# The home pose is GRASP_ARM (server.protocol.layout) with the shoulder raised.
HOME_SHOULDER_LIFT = -0.12
BOARD_SIZE = (0.90, 0.60, 0.024)  # length along x (between robots), width, thickness
BOARD_GRIP_INSET = 0.05  # grasp points this far inside the board's short edges
BOARD_MASS = 2.0
CLOTH_COUNT = (12, 8)  # vertices along x (between robots) and y; coarse: two robots + 15x15 ran at 0.48x real time
CLOTH_SPACING_X = 0.075


@dataclass(frozen=True)
class SceneBuild:
    xml: str
    spec: SceneSpec


@dataclass(frozen=True)
class ArmReach:
    """Grip-site position in the robot frame (forward, lateral, height) at GRASP_ARM."""

    forward: float
    lateral: float
    height: float


def arm_reach() -> ArmReach:
    xml = f"""<mujoco><default>{rm.robot_defaults()}</default><worldbody>
      {rm.robot_body("R_", rm.ROBOT_COLORS["A"])}</worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    for side in ("left", "right"):
        for joint, value in zip(ARM_JOINTS, GRASP_ARM, strict=True):
            data.joint(f"R_{side}_{joint}").qpos[0] = value
    mujoco.mj_forward(model, data)
    site = data.site("R_left_grip_site").xpos
    return ArmReach(forward=float(site[0]), lateral=float(site[1]), height=float(site[2]))


def _home_action() -> list[float]:
    arm = list(GRASP_ARM)
    arm[1] += HOME_SHOULDER_LIFT
    action = [0.0, 0.0, 0.0, *arm, 0.0, *arm, 0.0]
    action[LEFT_GRIPPER] = 0.0
    action[RIGHT_GRIPPER] = 0.0
    return action


def _robot_spec(robot: str, base: tuple[float, float, float]) -> RobotSpec:
    p = f"{robot}_"
    grippers = [
        GripperSpec(
            name=side,
            site=f"{p}{side}_grip_site",
            body=f"{p}{side}_gripper",
            ctrl_open=rm.FINGER_OPEN,
            ctrl_closed=0.0,
            joint=f"{p}{side}_finger_l",
            qpos_open=rm.FINGER_OPEN,
            qpos_closed=0.0,
        )
        for side in ("left", "right")
    ]
    actuators = [f"{p}base_vx", f"{p}base_vy", f"{p}base_omega"]
    for side in ("left", "right"):
        actuators += [f"{p}{side}_{j}" for j in ARM_JOINTS] + [f"{p}{side}_gripper"]
    return RobotSpec(
        robot=robot,
        actuators=actuators,
        base_joints=[f"{p}base_x", f"{p}base_y", f"{p}base_yaw"],
        arm_joints=[f"{p}{side}_{j}" for side in ("left", "right") for j in ARM_JOINTS],
        grippers=grippers,
        cameras={f"{side}_wrist": f"{p}{side}_wrist_cam" for side in ("left", "right")},
        initial_base=list(base),
        home=_home_action(),
    )


def _partner(base_x: float, hand_points: list[tuple[float, float, float]]) -> tuple[str, str]:
    """MJCF body, actuators and contact-free geoms of the Stage-1 human-like partner standing at
    (base_x, 0) and facing the table: -x from B's place (base_x > 0), +x from A's. Its body frame
    is turned with it, so its hands, springs and walking all act in its own frame."""
    hands, hand_acts = [], []
    skin, shirt = "0.87 0.72 0.60 1", "0.35 0.55 0.35 1"
    facing = -1.0 if base_x > 0 else 1.0  # +1: the partner faces +x (it stands in for A)
    yaw = 0.0 if facing < 0 else math.pi  # the figure's geometry is drawn facing -x
    for (hx, hy, hz), side in zip(hand_points, ("left", "right"), strict=True):
        # Hand position in the partner's frame: the world offset from its root, turned by -yaw.
        lx, ly = (hx - base_x, hy) if facing < 0 else (base_x - hx, -hy)
        hands.append(f"""
        <body name="partner_{side}_hand" pos="{lx} {ly} {hz}">
          <joint name="partner_{side}_hx" type="slide" axis="1 0 0" stiffness="150" damping="40"/>
          <joint name="partner_{side}_hy" type="slide" axis="0 1 0" stiffness="150" damping="40"/>
          <joint name="partner_{side}_hz" type="slide" axis="0 0 1" damping="40"/>
          <geom type="sphere" size="0.045" rgba="{skin}" class="visual" mass="0.5"/>
          <geom type="cylinder" fromto="0 0 0 {-lx * 0.9 - 0.1} {-ly * 0.4} {1.35 - hz}" size="0.04" rgba="{shirt}" class="visual" mass="0.5"/>
        </body>""")
        hand_acts.append(
            f'<position name="partner_{side}_hz_act" joint="partner_{side}_hz" kp="800" forcerange="-200 200"/>'
        )
    body = f"""
    <body name="partner" pos="{base_x} 0 0" euler="0 0 {yaw}">
      <joint name="partner_x" type="slide" axis="1 0 0" damping="30"/>
      <joint name="partner_y" type="slide" axis="0 1 0" damping="30"/>
      <joint name="partner_yaw" type="hinge" axis="0 0 1" damping="30"/>
      <geom type="cylinder" fromto="0.05 0.1 0.05 0.05 0.1 0.85" size="0.065" rgba="0.2 0.22 0.35 1" class="visual" mass="10"/>
      <geom type="cylinder" fromto="0.05 -0.1 0.05 0.05 -0.1 0.85" size="0.065" rgba="0.2 0.22 0.35 1" class="visual" mass="10"/>
      <geom type="cylinder" fromto="0.05 0 0.80 0.05 0 1.50" size="0.17" rgba="{shirt}" class="visual" mass="30"/>
      <geom type="sphere" size="0.11" pos="0.05 0 1.68" rgba="{skin}" class="visual" mass="5"/>
      {"".join(hands)}
    </body>"""
    actuators = "\n    ".join(
        [
            '<velocity name="partner_vx" joint="partner_x" kv="2000" forcerange="-1500 1500"/>',
            '<velocity name="partner_vy" joint="partner_y" kv="2000" forcerange="-1500 1500"/>',
            *hand_acts,
        ]
    )
    return body, actuators


def _partner_spec(grasps: list[GraspSlot], mirror: list[str]) -> PartnerSpec:
    return PartnerSpec(
        base_joints=["partner_x", "partner_y", "partner_yaw"],
        base_actuators=["partner_vx", "partner_vy"],
        hand_bodies=["partner_left_hand", "partner_right_hand"],
        hand_joints=[[f"partner_{s}_hx", f"partner_{s}_hy", f"partner_{s}_hz"] for s in ("left", "right")],
        hand_z_actuators=["partner_left_hz_act", "partner_right_hz_act"],
        grasps=grasps,
        body="partner",
        initial_base=[0.0, 0.0, 0.0],
        mirror_targets=mirror,
    )


def _scene_xml(bodies: str, actuators: str, equalities: str, table_top: float, table_half: tuple[float, float]) -> str:
    tx, ty = table_half
    leg = table_top - 0.02
    legs = "".join(
        f'<geom type="box" size="0.025 0.025 {leg / 2}" pos="{sx * (tx - 0.04)} {sy * (ty - 0.04)} {leg / 2}" '
        f'rgba="0.4 0.3 0.22 1" class="visual"/>'
        for sx in (-1, 1)
        for sy in (-1, 1)
    )
    return f"""<mujoco model="sai_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" solver="CG" iterations="30" tolerance="1e-8"/>
  <size memory="64M"/>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="0"/></visual>
  <default>{rm.robot_defaults()}</default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.78 0.80 0.82" rgb2="0.70 0.72 0.74" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" size="6 6 0.1" material="floor"/>
    <camera name="top" pos="0 0 2.5" xyaxes="1 0 0 0 1 0" fovy="60"/>
    <body name="table" pos="0 0 0">
      <geom name="table_top" type="box" size="{tx} {ty} 0.02" pos="0 0 {table_top - 0.02}" rgba="0.55 0.42 0.30 1"/>
      {legs}
    </body>
    {bodies}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
  <equality>
    {equalities}
  </equality>
</mujoco>"""


ROBOT_PLACES = {"A": (-1.0, 0.0), "B": (1.0, math.pi)}  # robot -> (side of the table in x, yaw)


def _robots_and_partner(
    human_for: str | None, reach: ArmReach, half_span: float
) -> tuple[list[str], list[str], list[str], dict[str, RobotSpec], float]:
    """Bodies/actuators/equalities of robots A and B, except the one the Stage-1 partner
    stands in for (`human_for`)."""
    if human_for not in (None, *ROBOT_PLACES):
        raise ValueError(f"the human-like partner stands in for robot A or B, not {human_for!r}")
    robot_x = half_span + reach.forward
    bodies, actuators, equalities, robots = [], [], [], {}
    for robot, (side, yaw) in ROBOT_PLACES.items():
        if robot == human_for:
            continue
        bodies.append(rm.robot_body(f"{robot}_", rm.ROBOT_COLORS[robot]))
        actuators.append(rm.robot_actuators(f"{robot}_"))
        equalities.append(rm.robot_equalities(f"{robot}_"))
        robots[robot] = _robot_spec(robot, (side * robot_x, 0.0, yaw))
    return bodies, actuators, equalities, robots, robot_x


def _grippers_of(robots: dict[str, RobotSpec]) -> list[tuple[str, GripperSpec]]:
    return [(r, g) for r, spec in robots.items() for g in spec.grippers]


def _grasp_equality(kind: str, name: str, body1: str, body2: str, active: bool) -> str:
    anchor = ' anchor="0 0 0"' if kind == "connect" else ""
    flag = "" if active else ' active="false"'
    solref = "0.01 1" if not active else "0.02 1"
    return f'<{kind} name="{name}" body1="{body1}" body2="{body2}"{anchor}{flag} solref="{solref}"/>'


def _robot_grasp_slots(
    robots: dict[str, RobotSpec], kind: str, targets: list[tuple[str, str, str]], equalities: list[str]
) -> list[GraspSlot]:
    """One inactive equality per (gripper, grasp target): any gripper may take any target."""
    slots = []
    for robot, gripper in _grippers_of(robots):
        for target, body, site in targets:
            eq = f"grasp_{robot}_{gripper.name}__{target.replace('/', '_')}"
            equalities.append(_grasp_equality(kind, eq, gripper.body, body, active=False))
            slots.append(
                GraspSlot(
                    equality=eq,
                    kind=kind,
                    gripper=f"{robot}/{gripper.name}",
                    target=target,
                    target_site=site,
                    target_body=body,
                )
            )
    return slots


def _add_partner(
    robot_x: float,
    hand_points: list[tuple[float, float, float]],
    kind: str,
    held: list[tuple[str, str, str, str]],
    mirror: list[str],
    bodies: list[str],
    actuators: list[str],
    equalities: list[str],
) -> PartnerSpec:
    """The Stage-1 partner at `robot_x` (the place of the robot it stands in for), holding `held`
    (side, target, body, site) from the start."""
    body, acts = _partner(robot_x, hand_points)
    bodies.append(body)
    actuators.append(acts)
    grasps = []
    for side, target, target_body, site in held:
        eq = f"partner_{side}__{target.replace('/', '_')}"
        equalities.append(_grasp_equality(kind, eq, f"partner_{side}_hand", target_body, active=True))
        grasps.append(
            GraspSlot(
                equality=eq,
                kind=kind,
                gripper=f"partner/{side}",
                target=target,
                target_site=site,
                target_body=target_body,
            )
        )
    return _partner_spec(grasps, mirror)


def build_painting(human_for: str | None = None) -> SceneBuild:
    reach = arm_reach()
    length, width, thick = BOARD_SIZE
    half_span = length / 2 - BOARD_GRIP_INSET
    bodies, actuators, equalities, robots, robot_x = _robots_and_partner(human_for, reach, half_span)
    board_z = reach.height
    handles = {  # grasp point name -> board-frame position
        "A_left": (-half_span, reach.lateral),
        "A_right": (-half_span, -reach.lateral),
        "B_left": (half_span, -reach.lateral),
        "B_right": (half_span, reach.lateral),
    }
    sites = "".join(
        f'<site name="board_{n}" pos="{x} {y} 0" size="0.015" rgba="0.9 0.9 0.1 0.8" group="5"/>'
        for n, (x, y) in handles.items()
    )
    bodies.append(f"""
    <body name="board" pos="0 0 {board_z}">
      <freejoint name="board_free"/>
      <geom name="board" type="box" size="{length / 2} {width / 2} {thick / 2}" mass="{BOARD_MASS}" rgba="0.62 0.45 0.26 1" friction="0.8"/>
      <geom type="box" size="{length / 2 - 0.04} {width / 2 - 0.04} 0.002" pos="0 0 {thick / 2}" rgba="0.25 0.45 0.65 1" class="visual"/>
      {sites}
    </body>""")
    targets = [(f"board/{h}", "board", f"board_{h}") for h in handles]
    slots = _robot_grasp_slots(robots, "weld", targets, equalities)
    partner_spec = None
    if human_for is not None:
        other = "A" if human_for == "B" else "B"
        side = ROBOT_PLACES[human_for][0]
        # Its hands take the grasp points of the robot it stands in for, left and right as that
        # robot's would; it lifts to match the other robot's side.
        points = [(*handles[f"{human_for}_{hand}"], board_z) for hand in ("left", "right")]
        held = [(hand, f"board/{human_for}_{hand}", "board", f"board_{human_for}_{hand}") for hand in ("left", "right")]
        mirror = [f"board_{other}_left", f"board_{other}_right"]
        partner_spec = _add_partner(side * robot_x, points, "weld", held, mirror, bodies, actuators, equalities)
    table_top = board_z - thick / 2
    xml = _scene_xml("".join(bodies), "\n    ".join(actuators), "\n    ".join(equalities), table_top, (0.32, 0.36))
    spec = SceneSpec(
        task="painting",
        robots=robots,
        grasp_slots=slots,
        shared_cameras={"top": "top"},
        object_body="board",
        object_joint="board_free",
        partner=partner_spec,
    )
    return SceneBuild(xml=xml, spec=spec)


def build_tablecloth(human_for: str | None = None) -> SceneBuild:
    reach = arm_reach()
    nx, ny = CLOTH_COUNT
    spacing_y = 2 * reach.lateral / (ny - 1)
    half_span = CLOTH_SPACING_X * (nx - 1) / 2
    bodies, actuators, equalities, robots, robot_x = _robots_and_partner(human_for, reach, half_span)
    radius = 0.008
    cloth_z = reach.height
    # flexcomp numbers vertices with y fastest: index = ix * ny + iy.
    corners = {"A_left": ny - 1, "A_right": 0, "B_left": (nx - 1) * ny, "B_right": nx * ny - 1}
    bodies.append(f"""
    <flexcomp name="cloth" type="grid" count="{nx} {ny} 1" spacing="{CLOTH_SPACING_X} {spacing_y} 0.05"
              pos="0 0 {cloth_z}" radius="{radius}" dim="2" mass="0.3" rgba="0.92 0.92 0.96 1">
      <edge equality="true" damping="0.02"/>
      <contact condim="3" selfcollide="none" solref="0.01 1" friction="0.6"/>
    </flexcomp>""")
    targets = [(f"cloth/{c}", f"cloth_{i}", "") for c, i in corners.items()]
    slots = _robot_grasp_slots(robots, "connect", targets, equalities)
    partner_spec = None
    if human_for is not None:
        other = "A" if human_for == "B" else "B"
        side = ROBOT_PLACES[human_for][0]
        # A's left corner is at +y, B's (facing -x) at -y: the hands take that robot's corners.
        hand_y = {("A", "left"): reach.lateral, ("A", "right"): -reach.lateral}
        hand_y |= {("B", "left"): -reach.lateral, ("B", "right"): reach.lateral}
        points = [(side * half_span, hand_y[(human_for, hand)], cloth_z) for hand in ("left", "right")]
        held = [
            (hand, f"cloth/{human_for}_{hand}", f"cloth_{corners[f'{human_for}_{hand}']}", "")
            for hand in ("left", "right")
        ]
        mirror = [f"cloth_{corners[f'{other}_left']}", f"cloth_{corners[f'{other}_right']}"]
        partner_spec = _add_partner(side * robot_x, points, "connect", held, mirror, bodies, actuators, equalities)
    table_top = cloth_z - radius
    xml = _scene_xml(
        "".join(bodies),
        "\n    ".join(actuators),
        "\n    ".join(equalities),
        table_top,
        (half_span + 0.05, reach.lateral + 0.12),
    )
    spec = SceneSpec(
        task="tablecloth",
        robots=robots,
        grasp_slots=slots,
        shared_cameras={"top": "top"},
        cloth=ClothSpec(flex="cloth", rows=nx, cols=ny, vertex_body_prefix="cloth"),
        partner=partner_spec,
    )
    return SceneBuild(xml=xml, spec=spec)


TASKS: dict[str, Callable[[str | None], SceneBuild]] = {
    "painting": build_painting,
    "tablecloth": build_tablecloth,
}


def build_scene(task: str, human_for: str | None = None) -> SceneBuild:
    """The task's scene with robots A and B, or with the Stage-1 human-like partner standing in
    for robot `human_for` ("A" or "B")."""
    try:
        builder = TASKS[task]
    except KeyError:
        raise ValueError(f"unknown task {task!r}; choose one of {sorted(TASKS)}") from None
    return builder(human_for)
