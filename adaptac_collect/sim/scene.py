"""The MuJoCo scene of the simulated rig, written as MJCF from the config and the one LEAP hand model."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from adaptac_collect.sim.config import HingedBoxSpec, ObjectSpec, SimRigConfig, initial_object_positions
from retarget.tactile_layout import PAD_NAMES
from retarget.hand_model import JOINT_NAMES, LeapHandModel, MjcfOptions

HAND_PREFIX = "hand_"
ARM_SLIDES = ("arm_x", "arm_y", "arm_z")
ARM_WRIST = "arm_wrist"
TCP_BODY = "tcp"
TABLE_GEOM = "table"
WORLD_CONTYPE = 1  # table, floor and objects; hand geoms use contype 2 / conaffinity 1 (see MjcfOptions)
FLOOR_BELOW_TABLE_M = 0.75
LIGHT_HEIGHT_M = 2.0


def look_at_axes(position, target) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MuJoCo camera axes (x right, y up, z backwards) for a camera at `position` looking at `target`."""
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("camera looks straight up or down; move camera_position or camera_look_at")
    right /= np.linalg.norm(right)
    back = -forward
    up = np.cross(back, right)
    return right, up, back


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def build_scene_xml(config: SimRigConfig, hand: LeapHandModel) -> str:
    arm, hcfg = config.arm, config.hand
    right, up, _ = look_at_axes(config.camera_position, config.camera_look_at)
    hand_options = MjcfOptions(joint_damping=hcfg.joint_damping_nmsprad, joint_armature=hcfg.joint_armature_kgm2,
                               geom_friction=config.contact_friction)
    positions = initial_object_positions(config)
    objects = [_object_xml(spec, positions[spec.name]) for spec in config.objects]
    objects += [_hinged_box_xml(spec) for spec in config.hinged_boxes]
    lo, hi = np.array(arm.workspace_min), np.array(arm.workspace_max)
    slides = []
    for k, (name, axis) in enumerate(zip(ARM_SLIDES, ("1 0 0", "0 1 0", "0 0 1"))):
        slides.append(f'<body name="{name}">'
                      f'<joint name="{name}" type="slide" axis="{axis}" range="{lo[k]:.9g} {hi[k]:.9g}"/>'
                      f'<inertial pos="0 0 0" mass="{arm.carriage_mass_kg:.9g}" diaginertia="1e-3 1e-3 1e-3"/>')
    hand_body = hand.mjcf_body(HAND_PREFIX, hand_options)
    table_hx, table_hy, table_hz = config.table_half_size
    cx, cy = config.table_centre_xy
    actuators = [
        f'    <position name="{name}" joint="{name}" kp="{arm.translational_stiffness_npm:.9g}" '
        f'dampratio="{arm.translational_damping_ratio:.9g}" ctrlrange="{lo[k]:.9g} {hi[k]:.9g}"/>'
        for k, name in enumerate(ARM_SLIDES)
    ]
    for k, joint in enumerate(JOINT_NAMES):
        actuators.append(
            f'    <position name="{HAND_PREFIX}{joint}" joint="{HAND_PREFIX}{joint}" kp="{hcfg.stiffness_nmprad:.9g}" '
            f'dampratio="{hcfg.damping_ratio:.9g}" ctrlrange="{hand.lower[k]:.9g} {hand.upper[k]:.9g}" '
            f'forcerange="{-hcfg.max_torque_nm:.9g} {hcfg.max_torque_nm:.9g}"/>')
    sensors = [f'    <touch name="{HAND_PREFIX}{pad}_touch" site="{HAND_PREFIX}{pad}_touch"/>' for pad in PAD_NAMES]
    shadow = "true" if config.render_shadows else "false"
    return f"""<mujoco model="adaptac_sim_rig">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{config.timestep_s:.9g}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <!-- extent 1 makes znear/zfar absolute metres -->
  <statistic extent="1" center="{_fmt(config.camera_look_at)}"/>
  <visual>
    <global offwidth="{config.image_width}" offheight="{config.image_height}"/>
    <map znear="{config.depth_near_m:.9g}" zfar="{config.depth_far_m:.9g}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
  </visual>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 {LIGHT_HEIGHT_M}" dir="0.3 0.2 -1" castshadow="{shadow}"
           diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" pos="0 0 {-FLOOR_BELOW_TABLE_M:.9g}" size="3 3 0.1" rgba="0.45 0.45 0.5 1"
          contype="{WORLD_CONTYPE}" conaffinity="{WORLD_CONTYPE}"/>
    <geom name="{TABLE_GEOM}" type="box" pos="{cx:.9g} {cy:.9g} {-table_hz:.9g}" size="{table_hx:.9g} {table_hy:.9g} {table_hz:.9g}"
          rgba="0.62 0.5 0.38 1" contype="{WORLD_CONTYPE}" conaffinity="{WORLD_CONTYPE}" friction="{_fmt(config.table_friction or config.contact_friction)}"/>
    <geom name="robot_pedestal" type="cylinder" pos="0 0 0.03" size="0.06 0.03" rgba="0.85 0.85 0.85 1"
          contype="0" conaffinity="0"/>
    <camera name="{config.camera_name}" pos="{_fmt(config.camera_position)}" xyaxes="{_fmt(right)} {_fmt(up)}"
            fovy="{config.camera_fovy_deg:.9g}"/>
{chr(10).join(objects)}
    {"".join(slides)}
      <body name="{TCP_BODY}">
        <joint name="{ARM_WRIST}" type="ball" damping="{arm.rotational_damping_nmsprad:.9g}"
               armature="{arm.wrist_armature_kgm2:.9g}"/>
        <inertial pos="0 0 0" mass="{arm.wrist_mass_kg:.9g}" diaginertia="1e-4 1e-4 1e-4"/>
        <site name="{TCP_BODY}" size="0.005" rgba="1 1 0 0"/>
        <geom name="flange" type="cylinder" size="0.035 0.006" pos="0 0 -0.006" rgba="0.85 0.85 0.85 1"
              contype="0" conaffinity="0" mass="0"/>
{hand_body}      </body>
    {"</body>" * len(ARM_SLIDES)}
  </worldbody>
  <actuator>
{chr(10).join(actuators)}
  </actuator>
  <sensor>
{chr(10).join(sensors)}
  </sensor>
</mujoco>
"""


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _object_xml(spec: ObjectSpec, position) -> str:
    friction = f'friction="{spec.friction:.9g} 0.005 0.0001" condim="4"'
    geoms = [f'      <geom name="{spec.name}" type="{spec.shape}" size="{_fmt(spec.size)}" mass="{spec.mass:.9g}" '
             f'rgba="{_fmt(spec.rgba)}" {friction}/>']
    if spec.handle_size is not None:
        hx, hy, hz = spec.handle_size
        geoms.append(f'      <geom name="{spec.name}_handle" type="box" size="{hx:.9g} {hy:.9g} {hz:.9g}" '
                     f'pos="{spec.size[0] + hx:.9g} 0 0" mass="{0.1 * spec.mass:.9g}" rgba="{_fmt(spec.rgba)}" '
                     f'{friction}/>')
    return (f'    <body name="{spec.name}" pos="{_fmt(position)}" quat="{_fmt(_yaw_quat(spec.yaw_rad))}">\n'
            f'      <freejoint name="{spec.name}"/>\n' + "\n".join(geoms) + "\n    </body>")


def _hinged_box_xml(spec: HingedBoxSpec) -> str:
    """A static base on the table and a lid on a hinge along the base's top edge at local +x."""
    bx, by, bz = spec.base_size
    t = spec.lid_thickness
    tx, ty, tz = spec.tab_size
    friction = f'friction="{spec.friction:.9g} 0.005 0.0001" condim="4"'
    x, y = spec.position[0], spec.position[1]
    return (
        f'    <body name="{spec.name}" pos="{x:.9g} {y:.9g} 0" quat="{_fmt(_yaw_quat(spec.yaw_rad))}">\n'
        f'      <geom name="{spec.name}" type="box" size="{bx:.9g} {by:.9g} {bz:.9g}" pos="0 0 {bz:.9g}" '
        f'rgba="{_fmt(spec.rgba)}" {friction}/>\n'
        # the lid's frame sits on the hinge line; +y axis: a positive angle lifts the lid's front (local -x) edge
        f'      <body name="{spec.lid_body}" pos="{bx:.9g} 0 {2 * bz:.9g}">\n'
        f'        <joint name="{spec.hinge_joint}" type="hinge" axis="0 1 0" range="0 {spec.open_stop_rad:.9g}" '
        f'damping="{spec.hinge_damping:.9g}" frictionloss="{spec.hinge_friction:.9g}"/>\n'
        f'        <geom name="{spec.lid_body}" type="box" size="{bx:.9g} {by:.9g} {t:.9g}" pos="{-bx:.9g} 0 {t:.9g}" '
        f'mass="{spec.lid_mass:.9g}" rgba="{_fmt(spec.lid_rgba)}" {friction}/>\n'
        f'        <geom name="{spec.name}_tab" type="box" size="{tx:.9g} {ty:.9g} {tz:.9g}" '
        f'pos="{-2 * bx + tx:.9g} 0 {2 * t + tz:.9g}" mass="{0.1 * spec.lid_mass:.9g}" rgba="{_fmt(spec.lid_rgba)}" '
        f'{friction}/>\n'
        f"      </body>\n    </body>")


@dataclass
class SceneIndex:
    """Ids and addresses into the compiled model, looked up once."""

    hand_qpos: np.ndarray  # (16,) qpos addresses of the hand joints, joint-name order
    hand_dof: np.ndarray  # (16,) dof addresses
    hand_actuators: np.ndarray  # (16,)
    arm_slide_qpos: np.ndarray  # (3,)
    arm_slide_dof: np.ndarray  # (3,)
    arm_actuators: np.ndarray  # (3,)
    wrist_qpos: int  # 4 qpos (quaternion)
    wrist_dof: int  # 3 dofs
    tcp_body: int
    hand_bodies: np.ndarray  # bodies of the hand subtree (incl. the tcp body)
    pad_geoms: np.ndarray  # (8,) in PAD_NAMES order
    pad_touch_sensors: np.ndarray  # (8,) sensor ids
    tip_sites: dict[str, int]  # finger -> site id
    object_bodies: dict[str, int]
    object_qpos: dict[str, int]
    camera: int
    hinge_qpos: dict[str, int]  # hinged box name -> qpos address of its lid's hinge
    hinge_dof: dict[str, int]
    object_geoms: dict[str, np.ndarray]  # object or hinged box name -> its geoms (lid and tab included)

    @classmethod
    def build(cls, model: mujoco.MjModel, config: SimRigConfig) -> "SceneIndex":
        from retarget.hand_model import FINGERTIP_LINKS

        def jid(name):
            return model.joint(name).id

        hand_j = [jid(HAND_PREFIX + n) for n in JOINT_NAMES]
        slide_j = [jid(n) for n in ARM_SLIDES]
        wrist = jid(ARM_WRIST)
        tcp = model.body(TCP_BODY).id
        subtree = [b for b in range(model.nbody) if _is_descendant(model, b, tcp)]
        return cls(
            hand_qpos=np.array([model.jnt_qposadr[j] for j in hand_j]),
            hand_dof=np.array([model.jnt_dofadr[j] for j in hand_j]),
            hand_actuators=np.array([model.actuator(HAND_PREFIX + n).id for n in JOINT_NAMES]),
            arm_slide_qpos=np.array([model.jnt_qposadr[j] for j in slide_j]),
            arm_slide_dof=np.array([model.jnt_dofadr[j] for j in slide_j]),
            arm_actuators=np.array([model.actuator(n).id for n in ARM_SLIDES]),
            wrist_qpos=int(model.jnt_qposadr[wrist]),
            wrist_dof=int(model.jnt_dofadr[wrist]),
            tcp_body=tcp,
            hand_bodies=np.array(subtree),
            pad_geoms=np.array([model.geom(f"{HAND_PREFIX}{pad}_pad").id for pad in PAD_NAMES]),
            pad_touch_sensors=np.array([model.sensor(f"{HAND_PREFIX}{pad}_touch").id for pad in PAD_NAMES]),
            tip_sites={f: model.site(HAND_PREFIX + link).id for f, link in FINGERTIP_LINKS.items()},
            object_bodies={o.name: model.body(o.name).id for o in config.objects},
            object_qpos={o.name: int(model.jnt_qposadr[jid(o.name)]) for o in config.objects},
            camera=model.camera(config.camera_name).id,
            hinge_qpos={b.name: int(model.jnt_qposadr[jid(b.hinge_joint)]) for b in config.hinged_boxes},
            hinge_dof={b.name: int(model.jnt_dofadr[jid(b.hinge_joint)]) for b in config.hinged_boxes},
            object_geoms={name: np.flatnonzero(np.isin(model.geom_bodyid, [b for b in range(model.nbody)
                                                                           if _is_descendant(model, b, body)]))
                          for name, body in [(o.name, model.body(o.name).id) for o in config.objects]
                          + [(b.name, model.body(b.name).id) for b in config.hinged_boxes]},
        )


def _is_descendant(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = model.body_parentid[body]
    return ancestor == 0
