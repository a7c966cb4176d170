"""The tabletop scene as programmatic MJCF: geometry constants, the model builder and name lookups.

One model holds the whole object pool (every colour x shape, every plate colour); an episode places the
objects it uses on the table and parks the rest out of sight with collisions and gravity switched off, so
a reset never recompiles. World frame: table top at z = 0, the gripper starts on the -x side ("the robot"),
+y is the robot's left (and the left of the agentview image).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from worldpilot.sim.tabletop.meshes import Box, box_geoms, boxes_mesh

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.12, 0.10),
    "green": (0.12, 0.68, 0.20),
    "blue": (0.12, 0.30, 0.90),
    "yellow": (0.95, 0.82, 0.10),
}
# The layout axis's extra objects and plate are recoloured to these at evaluation: colours no training scene shows
# (the objects are the four above; the plates their lighter shades; the container white, the drawer brown), so an
# evaluation distractor is an object the policy has never seen, as LIBERO-Plus's layout axis adds unseen objects.
EVAL_COLORS: dict[str, tuple[float, float, float]] = {
    "purple": (0.48, 0.16, 0.68),
    "orange": (1.00, 0.50, 0.04),
    "cyan": (0.04, 0.74, 0.80),
    "magenta": (0.86, 0.08, 0.62),
}
SHAPES = ("block", "cylinder")
OBJECT_HALF = 0.025  # blocks are 5 cm cubes, cylinders 5 cm tall with radius 2.4 cm
CYL_RADIUS = 0.024
OBJECT_MASS = 0.08

PLATE_RADIUS = 0.05
PLATE_HALF_H = 0.004

BOX_INNER = 0.055  # container: open box, interior half width
BOX_WALL = 0.006
BOX_HEIGHT = 0.05

# Drawer: a tray sliding along -x (toward the robot) out of a housing with a top plate.
TRAY_IN_X, TRAY_IN_Y = 0.07, 0.075  # interior half sizes
TRAY_WALL, TRAY_TOP, TRAY_BOTTOM = 0.007, 0.055, 0.006  # wall half-thickness, wall top z, floor top z
HANDLE_OUT, HANDLE_HALF_Y, HANDLE_Z = 0.045, 0.055, 0.035  # bar distance from the front face, half length, height
DRAWER_TRAVEL = 0.15

# Gripper geometry; the tool centre point (TCP) is the fingertip level between the fingers.
PALM_HALF = (0.012, 0.060, 0.012)
FINGER_HALF = (0.007, 0.006, 0.035)
TCP_OFFSET = PALM_HALF[2] + 2 * FINGER_HALF[2]  # hand origin (palm centre) to fingertips, from the geometry
FINGER_OPEN, FINGER_CLOSED = 0.04, 0.008  # half gap between finger inner faces; closed fingers never touch
FINGER_TRAVEL = FINGER_OPEN - FINGER_CLOSED
FINGER_FORCE = 15.0

TABLE_HALF = (0.42, 0.50)
FLOOR_Z = -0.76
TIMESTEP = 0.004
HIDDEN_GROUP = 4  # geom group the renderer skips: parked objects and plates
N_SUBSTEPS = 25  # 10 Hz control


@dataclass(frozen=True)
class SceneIds:
    """Integer ids into the compiled model, looked up once."""

    hand_body: int
    hand_qpos: int  # qpos address of the hand's free joint
    mocap: int
    finger_qpos: tuple[int, int]
    finger_geoms: tuple[int, ...]
    hand_geoms: tuple[int, ...]
    objects: dict[str, int]  # name -> body id
    object_qpos: dict[str, int]  # name -> qpos address of its free joint
    object_qvel: dict[str, int]
    object_geom: dict[str, int]
    plates: dict[str, int]  # colour -> body id
    plate_geom: dict[str, int]
    container: int
    container_geoms: tuple[int, ...]
    housing: int
    drawer_body: int
    drawer_qpos: int
    drawer_qvel: int
    wrist_cam: int
    light_ids: tuple[int, ...]
    table_geom: int
    room_geom: int

    def geom_of(self, name: str) -> int:
        """The geom of an object (`red_block`) or a plate (`plate_red`), by the name the scene gives it."""
        return self.plate_geom[name.removeprefix("plate_")] if name.startswith("plate_") else self.object_geom[name]


def object_names() -> list[str]:
    return [f"{c}_{s}" for c in COLORS for s in SHAPES]


def _rgba(c: tuple[float, float, float], a: float = 1.0) -> str:
    return f"{c[0]:.3f} {c[1]:.3f} {c[2]:.3f} {a}"


def _assets() -> str:
    # Alternative table / floor / wall looks for the background axis; switched with geom_matid, no re-upload.
    tex_attrs = {
        "t_wood": 'builtin="flat" rgb1=".55 .40 .26" width="32" height="32" mark="random" random="0.12" markrgb=".45 .32 .2"',
        "t_floor": 'builtin="checker" rgb1=".32 .32 .34" rgb2=".26 .26 .28" width="64" height="64"',
        "t_room": 'builtin="flat" rgb1=".72 .72 .68" width="32" height="32" mark="random" random="0.08" markrgb=".6 .6 .58"',
        "t_check": 'builtin="checker" rgb1=".9 .9 .9" rgb2=".15 .15 .15" width="64" height="64"',
        "t_grad": 'builtin="gradient" rgb1=".9 .5 .2" rgb2=".1 .2 .5" width="64" height="64"',
        "t_noise": 'builtin="flat" rgb1=".5 .5 .5" width="64" height="64" mark="random" random="0.6" markrgb="1 1 1"',
        "t_stripe": 'builtin="checker" rgb1=".2 .6 .3" rgb2=".8 .8 .3" width="8" height="256"',
        # the training pool's looks (perturbations.TRAIN_MATERIALS): randomized training data swaps only these in,
        # the evaluation's background axis only the ones above (docs/protocol.md)
        "t_tr_cross": 'builtin="flat" rgb1=".35 .45 .55" width="64" height="64" mark="cross" markrgb=".85 .8 .7"',
        "t_tr_edge": 'builtin="checker" rgb1=".6 .3 .35" rgb2=".5 .25 .3" width="64" height="64" mark="edge" markrgb=".1 .1 .1"',
        "t_tr_speck": 'builtin="flat" rgb1=".25 .35 .2" width="64" height="64" mark="random" random="0.3" markrgb=".9 .7 .2"',
        "t_tr_grad": 'builtin="gradient" rgb1=".3 .8 .7" rgb2=".4 .1 .3" width="64" height="64"',
        "t_tr_tile": 'builtin="checker" rgb1=".75 .7 .6" rgb2=".45 .5 .6" width="128" height="32"',
    }
    tex = [f'<texture name="{n}" type="2d" {a}/>' for n, a in tex_attrs.items()]
    mats = [
        '<material name="m_table" texture="t_wood" texrepeat="3 3"/>',
        '<material name="m_floor" texture="t_floor" texrepeat="8 8"/>',
        '<material name="m_room" texture="t_room" texrepeat="2 2"/>',
        '<material name="m_check" texture="t_check" texrepeat="6 6"/>',
        '<material name="m_grad" texture="t_grad" texrepeat="1 1"/>',
        '<material name="m_noise" texture="t_noise" texrepeat="4 4"/>',
        '<material name="m_stripe" texture="t_stripe" texrepeat="4 4"/>',
        '<material name="m_plain" rgba="1 1 1 1"/>',
        '<material name="m_tr_cross" texture="t_tr_cross" texrepeat="5 5"/>',
        '<material name="m_tr_edge" texture="t_tr_edge" texrepeat="3 3"/>',
        '<material name="m_tr_speck" texture="t_tr_speck" texrepeat="4 4"/>',
        '<material name="m_tr_grad" texture="t_tr_grad" texrepeat="2 2"/>',
        '<material name="m_tr_tile" texture="t_tr_tile" texrepeat="4 4"/>',
    ]
    return "<asset>" + "".join(tex + mats) + "</asset>"


def _gripper() -> str:
    px, py, pz = PALM_HALF
    fx, fy, fz = FINGER_HALF
    fz_c = -pz - fz
    y0 = FINGER_OPEN + fy
    wrist = 'pos="-0.055 0 -0.005" xyaxes="0 -1 0 0.83 0 0.56" fovy="75"'
    return f"""
    <body name="mocap" mocap="true" pos="-0.12 0 0.3"/>
    <body name="hand" pos="-0.12 0 0.3" gravcomp="1">
      <freejoint name="hand_free"/>
      <geom name="palm" class="grip" type="box" size="{px} {py} {pz}" rgba=".25 .25 .28 1" mass="0.3"/>
      <camera name="wrist" {wrist}/>
      <body name="finger_l" pos="0 {y0} {fz_c}" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 -1 0" range="0 {FINGER_TRAVEL}" damping="20"/>
        <geom name="finger_l" class="grip" type="box" size="{fx} {fy} {fz}" rgba=".85 .85 .88 1" mass="0.05"/>
      </body>
      <body name="finger_r" pos="0 {-y0} {fz_c}" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL}" damping="20"/>
        <geom name="finger_r" class="grip" type="box" size="{fx} {fy} {fz}" rgba=".85 .85 .88 1" mass="0.05"/>
      </body>
    </body>"""


def _objects() -> str:
    out = []
    for i, name in enumerate(object_names()):
        color, shape = name.split("_")
        rgba = _rgba(COLORS[color])
        pos = f"{2.0 + 0.2 * i:.2f} 2 -0.5"  # parked; placed per episode
        if shape == "block":
            g = f'type="box" size="{OBJECT_HALF} {OBJECT_HALF} {OBJECT_HALF}"'
        else:
            g = f'type="cylinder" size="{CYL_RADIUS} {OBJECT_HALF}"'
        out.append(
            f'<body name="{name}" pos="{pos}"><freejoint name="{name}"/>'
            f'<geom name="{name}" class="obj" {g} rgba="{rgba}" mass="{OBJECT_MASS}"/></body>'
        )
    for i, color in enumerate(COLORS):
        c = tuple(0.35 + 0.65 * v for v in COLORS[color])  # lighter than the objects of the same colour
        out.append(
            f'<body name="plate_{color}" pos="{2.0 + 0.2 * i:.2f} -2 -0.5"><geom name="plate_{color}" class="static"'
            f' type="cylinder" size="{PLATE_RADIUS} {PLATE_HALF_H}" pos="0 0 {PLATE_HALF_H}" rgba="{_rgba(c)}"/></body>'
        )
    return "".join(out)


def _container_boxes() -> list[Box]:
    w, t, h = BOX_INNER, BOX_WALL, BOX_HEIGHT
    boxes: list[Box] = [((0, 0, 0.003), (w + 2 * t, w + 2 * t, 0.003))]
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        half = (t, w + 2 * t, h / 2) if sx else (w + 2 * t, t, h / 2)
        boxes.append(((sx * (w + t), sy * (w + t), h / 2), half))
    return boxes


def _tray_boxes() -> tuple[list[Box], list[Box]]:
    """(tray, handle) boxes in the drawer body frame (origin: tray centre on the table)."""
    ix, iy, t = TRAY_IN_X, TRAY_IN_Y, TRAY_WALL
    ox, oy = ix + 2 * t, iy + 2 * t
    wall_h = (TRAY_TOP - TRAY_BOTTOM) / 2
    wall_z = TRAY_BOTTOM + wall_h
    tray: list[Box] = [
        ((0, 0, TRAY_BOTTOM / 2 + 0.001), (ox, oy, TRAY_BOTTOM / 2 - 0.001)),
        ((ix + t, 0, wall_z), (t, oy, wall_h)),
        ((-(ix + t), 0, wall_z + 0.005), (t, oy, wall_h + 0.005)),  # front, a little taller
        ((0, iy + t, wall_z), (ix, t, wall_h)),
        ((0, -(iy + t), wall_z), (ix, t, wall_h)),
    ]
    handle: list[Box] = [((-ox - HANDLE_OUT, 0, HANDLE_Z), (0.006, HANDLE_HALF_Y, 0.006))]
    for sy in (1, -1):
        handle.append(((-ox - HANDLE_OUT / 2, sy * (HANDLE_HALF_Y - 0.006), HANDLE_Z), (HANDLE_OUT / 2, 0.005, 0.005)))
    return tray, handle


def _housing_boxes() -> list[Box]:
    ox, oy, t = TRAY_IN_X + 2 * TRAY_WALL, TRAY_IN_Y + 2 * TRAY_WALL, TRAY_WALL
    hy = oy + 0.004 + t  # side wall centre, 4 mm clear of the tray
    top_z = TRAY_TOP + 0.012
    return [
        ((0.005, hy, top_z / 2), (ox + 0.005, t, top_z / 2)),
        ((0.005, -hy, top_z / 2), (ox + 0.005, t, top_z / 2)),
        ((ox + 0.01 + t, 0, top_z / 2), (t, hy + t, top_z / 2)),
        ((0.005, 0, top_z + 0.006), (ox + 0.005 + t, hy + t, 0.006)),
    ]


def _room_boxes() -> list[Box]:
    z0 = FLOOR_Z
    return [
        ((0.3, 0, z0 - 0.01), (2.5, 2.5, 0.01)),  # floor
        ((1.4, 0, z0 + 1.0), (0.01, 2.5, 1.0)),  # wall behind the table (seen by agentview)
        ((0.3, 2.2, z0 + 1.0), (2.5, 0.01, 1.0)),
        ((0.3, -2.2, z0 + 1.0), (2.5, 0.01, 1.0)),
    ]


def _furniture() -> str:
    tray, handle = _tray_boxes()
    return (
        '<body name="container" pos="2 0 -0.5">'
        + box_geoms("box_", _container_boxes(), "static")
        + '<geom name="box_vis" class="vis" type="mesh" mesh="container_vis" rgba=".92 .92 .9 1"/></body>'
        + '<body name="housing" pos="0.17 0.23 0">'
        + box_geoms("housing_", _housing_boxes(), "static")
        + '<geom name="housing_vis" class="vis" type="mesh" mesh="housing_vis" rgba=".60 .46 .32 1"/>'
        + f'<body name="drawer"><joint name="drawer" type="slide" axis="-1 0 0" range="0 {DRAWER_TRAVEL}"'
        + ' damping="3" frictionloss="0.05"/>'
        + box_geoms("tray_", tray, "tray")
        + box_geoms("handle_", handle, "tray")
        + '<geom name="tray_vis" class="vis" type="mesh" mesh="tray_vis" rgba=".70 .55 .40 1"/>'
        + '<geom name="handle_vis" class="vis" type="mesh" mesh="handle_vis" rgba=".15 .15 .15 1"/>'
        + "</body></body>"
    )


def _meshes() -> str:
    tray, handle = _tray_boxes()
    return "".join(
        [
            boxes_mesh("container_vis", _container_boxes()),
            boxes_mesh("housing_vis", _housing_boxes()),
            boxes_mesh("tray_vis", tray),
            boxes_mesh("handle_vis", handle),
            boxes_mesh("room_vis", _room_boxes(), uv_scale=1.0),
        ]
    )


def build_mjcf(buffer_size: int = 64) -> str:
    """MJCF text of the full scene (all pooled objects parked; `TabletopEnv.reset` lays out an episode)."""
    tx, ty = TABLE_HALF
    return f"""<mujoco model="worldpilot_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="{buffer_size}" offheight="{buffer_size}" fovy="50"/>
    <headlight active="0"/>
    <map znear="0.01" zfar="20"/>
  </visual>
  <statistic extent="1.5" center="0 0 0"/>
  {_assets()}
  <asset>{_meshes()}</asset>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="static"><geom contype="1" conaffinity="0" condim="3" friction="0.6 0.005 0.0001"
      priority="1"/></default>
    <default class="obj"><geom contype="2" conaffinity="3" condim="4" friction="1.5 0.01 0.0005"/></default>
    <default class="grip"><geom contype="2" conaffinity="3" condim="4" friction="1.5 0.01 0.0005"/></default>
    <default class="tray"><geom contype="4" conaffinity="2" condim="3" friction="0.6 0.005 0.0001"
      priority="1"/></default>
    <default class="vis"><geom contype="0" conaffinity="0" group="1" density="0"/></default>
  </default>
  <worldbody>
    <light name="key" directional="true" pos="0 0 2" dir="0.3 0.2 -1" diffuse=".75 .75 .75" ambient=".35 .35 .35"
      specular=".1 .1 .1" castshadow="false"/>
    <geom name="room" class="vis" type="mesh" mesh="room_vis" material="m_room"/>
    <geom name="table" class="vis" type="box" pos="0 0 {FLOOR_Z / 2}" size="{tx} {ty} {-FLOOR_Z / 2}"
      material="m_table"/>
    <geom name="table_top" class="static" type="plane" size="{tx} {ty} 0.1" group="3"/>
    {_gripper()}
    {_objects()}
    {_furniture()}
  </worldbody>
  <equality><weld body1="mocap" body2="hand" solref="0.01 1"/></equality>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="1500" forcerange="-{FINGER_FORCE} {FINGER_FORCE}"
      ctrlrange="0 {FINGER_TRAVEL}"/>
    <position name="finger_r" joint="finger_r" kp="1500" forcerange="-{FINGER_FORCE} {FINGER_FORCE}"
      ctrlrange="0 {FINGER_TRAVEL}"/>
  </actuator>
</mujoco>"""


def build_model(buffer_size: int = 64) -> tuple[mujoco.MjModel, SceneIds]:
    """Compile the scene and look up the ids the env, the experts and the perturbations use."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(buffer_size))

    def oid(kind: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(model, kind, name)
        if i < 0:
            raise KeyError(name)
        return i

    B, G, J = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_JOINT
    names = object_names()
    hand = oid(B, "hand")
    ids = SceneIds(
        hand_body=hand,
        hand_qpos=int(model.jnt_qposadr[oid(J, "hand_free")]),
        mocap=int(model.body_mocapid[oid(B, "mocap")]),
        finger_qpos=tuple(int(model.jnt_qposadr[oid(J, f)]) for f in ("finger_l", "finger_r")),
        finger_geoms=(oid(G, "finger_l"), oid(G, "finger_r")),
        hand_geoms=(oid(G, "palm"), oid(G, "finger_l"), oid(G, "finger_r")),
        objects={n: oid(B, n) for n in names},
        object_qpos={n: int(model.jnt_qposadr[oid(J, n)]) for n in names},
        object_qvel={n: int(model.jnt_dofadr[oid(J, n)]) for n in names},
        object_geom={n: oid(G, n) for n in names},
        plates={c: oid(B, f"plate_{c}") for c in COLORS},
        plate_geom={c: oid(G, f"plate_{c}") for c in COLORS},
        container=oid(B, "container"),
        container_geoms=tuple(oid(G, f"box_{i}") for i in range(5)),
        housing=oid(B, "housing"),
        drawer_body=oid(B, "drawer"),
        drawer_qpos=int(model.jnt_qposadr[oid(J, "drawer")]),
        drawer_qvel=int(model.jnt_dofadr[oid(J, "drawer")]),
        wrist_cam=oid(mujoco.mjtObj.mjOBJ_CAMERA, "wrist"),
        light_ids=(oid(mujoco.mjtObj.mjOBJ_LIGHT, "key"),),
        table_geom=oid(G, "table"),
        room_geom=oid(G, "room"),
    )
    return model, ids


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_yaw(q: np.ndarray) -> float:
    """Yaw of a quaternion (w, x, y, z) about world z."""
    w, x, y, z = q
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
