"""Configuration of the simulated rig: every constant of the scene, the controllers and the sensor rates, in one place.

Frames: the world frame is the robot base frame; its origin sits on the table top (z = 0 is the table surface), +x
points away from the robot over the table. The TCP is the LEAP hand's `base` link (its mounting flange).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from retarget.hand_model import JOINT_EFFORT_NM, SIDES

OBJECT_SHAPES = ("box", "cylinder", "sphere")
# Palm down, fingers along +x: the hand base's x (palm normal) maps to world -z, its z (fingers) to world +x.
PALM_DOWN_QUAT = (0.7071067811865476, 0.0, 0.7071067811865476, 0.0)


@dataclass(frozen=True)
class ObjectSpec:
    """A free rigid object on the table. `size` uses MuJoCo half-sizes: box (hx, hy, hz), cylinder (radius,
    half-height), sphere (radius,). `position` is the initial centre in the base frame (m)."""

    name: str
    shape: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    mass: float = 0.1
    rgba: tuple[float, float, float, float] = (0.8, 0.2, 0.2, 1.0)
    friction: float = 1.0
    yaw_rad: float = 0.0  # initial rotation about the vertical
    # a box handle (half-sizes) on the object's local +x side, e.g. a cup's handle: what makes a cylinder's yaw visible
    handle_size: tuple[float, float, float] | None = None

    def __post_init__(self):
        expected = {"box": 3, "cylinder": 2, "sphere": 1}
        if self.shape not in expected:
            raise ValueError(f"object {self.name!r}: shape must be one of {OBJECT_SHAPES}, got {self.shape!r}")
        if len(self.size) != expected[self.shape] or min(self.size) <= 0:
            raise ValueError(f"object {self.name!r}: a {self.shape} needs {expected[self.shape]} positive half-size(s), "
                             f"got {self.size}")
        if len(self.position) != 3:
            raise ValueError(f"object {self.name!r}: position needs 3 values (x, y, z in m), got {self.position}")
        _check_common(f"object {self.name!r}", self.mass, self.friction, self.rgba)
        if self.handle_size is not None and (len(self.handle_size) != 3 or min(self.handle_size) <= 0):
            raise ValueError(f"object {self.name!r}: handle_size needs 3 positive half-sizes, got {self.handle_size}")

    @property
    def footprint_radius(self) -> float:
        """Radius of the object's footprint on the table (handle included)."""
        if self.shape == "box":
            radius = float(np.hypot(self.size[0], self.size[1]))
        else:
            radius = float(self.size[0])
        if self.handle_size is not None:
            radius = max(radius, float(self.size[0]) + 2 * self.handle_size[0])
        return radius

    @property
    def half_height(self) -> float:
        return self.size[2] if self.shape == "box" else self.size[1] if self.shape == "cylinder" else self.size[0]


def _check_common(what: str, mass: float, friction: float, rgba) -> None:
    if not mass > 0:
        raise ValueError(f"{what}: mass must be positive (kg), got {mass}")
    if not friction > 0:
        raise ValueError(f"{what}: friction must be positive, got {friction}")
    if len(rgba) != 4 or not all(0.0 <= c <= 1.0 for c in rgba):
        raise ValueError(f"{what}: rgba needs 4 values in [0, 1] (red, green, blue, alpha), got {rgba}")


@dataclass(frozen=True)
class HingedBoxSpec:
    """A box fixed to the table with a lid hinged along the box's far top edge (local +x side; the lid opens
    towards local +x over the hinge). A tab on the lid's front edge is what a hand pinches to lift it. The lid's
    joint stops at `open_stop_rad`: past the vertical the lid rests open on the stop, before it gravity closes it.
    Sizes are MuJoCo half-sizes (m); `position` is the centre of the box's base on the table (z ignored: 0)."""

    name: str = "box"
    position: tuple[float, float, float] = (0.5, 0.0, 0.0)
    yaw_rad: float = 0.0
    base_size: tuple[float, float, float] = (0.06, 0.08, 0.04)
    lid_thickness: float = 0.006  # half-thickness
    lid_mass: float = 0.08
    tab_size: tuple[float, float, float] = (0.006, 0.015, 0.018)
    hinge_damping: float = 0.002  # N m s / rad
    hinge_friction: float = 0.002  # N m (dry friction of the hinge)
    open_stop_rad: float = 2.2
    friction: float = 1.0
    rgba: tuple[float, float, float, float] = (0.55, 0.35, 0.2, 1.0)
    lid_rgba: tuple[float, float, float, float] = (0.75, 0.55, 0.3, 1.0)

    def __post_init__(self):
        what = f"hinged box {self.name!r}"
        for key in ("base_size", "tab_size"):
            value = getattr(self, key)
            if len(value) != 3 or min(value) <= 0:
                raise ValueError(f"{what}: {key} needs 3 positive half-sizes (m), got {value}")
        if self.lid_thickness <= 0:
            raise ValueError(f"{what}: lid_thickness must be positive, got {self.lid_thickness}")
        if not np.pi / 2 < self.open_stop_rad < np.pi:
            raise ValueError(f"{what}: open_stop_rad must lie past the vertical and below flat open (pi/2 .. pi), "
                             f"got {self.open_stop_rad}")
        if self.hinge_damping < 0 or self.hinge_friction < 0:
            raise ValueError(f"{what}: hinge_damping and hinge_friction must be >= 0")
        _check_common(what, self.lid_mass, self.friction, self.rgba)
        _check_common(what, self.lid_mass, self.friction, self.lid_rgba)

    @property
    def hinge_joint(self) -> str:
        return f"{self.name}_hinge"

    @property
    def lid_body(self) -> str:
        return f"{self.name}_lid"

    @property
    def footprint_radius(self) -> float:
        return float(np.hypot(self.base_size[0], self.base_size[1]))


@dataclass(frozen=True)
class DepthNoiseConfig:
    """A model of the Intel RealSense L515's depth errors (the paper's camera), applied to the rendered depth:
    Gaussian noise whose sigma grows with the square of the depth, holes at depth edges (the mixed pixels the
    camera's filters drop), and missing returns on dark (absorbing) and shiny (specular: near-white) surfaces,
    judged from the colour of the same pixel. Deterministic from the rig's seed and the frame index."""

    enabled: bool = False
    sigma_mm: float = 1.0  # at 0 m
    sigma_mm_per_m2: float = 2.5  # growth with depth squared (time-of-flight: ~3.5 mm at 1 m)
    edge_jump_mm: float = 25.0  # a neighbour this much nearer/farther makes a pixel an edge
    edge_hole_probability: float = 0.6
    dark_luminance: float = 40.0  # 0..255: darker pixels return weakly
    dark_hole_probability: float = 0.7
    shiny_luminance: float = 245.0  # brighter pixels are treated as specular highlights
    shiny_hole_probability: float = 0.8

    def __post_init__(self):
        if self.sigma_mm < 0 or self.sigma_mm_per_m2 < 0 or self.edge_jump_mm <= 0:
            raise ValueError("depth_noise: sigma_mm and sigma_mm_per_m2 must be >= 0 and edge_jump_mm > 0")
        for key in ("edge_hole_probability", "dark_hole_probability", "shiny_hole_probability"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise ValueError(f"depth_noise: {key} must lie in [0, 1], got {getattr(self, key)}")


# The cylinder comes first: it is what the scripted operator picks by default (tall enough for a top-down grasp
# that keeps the under-palm thumb off the table).
DEFAULT_OBJECTS = (
    ObjectSpec("cylinder", "cylinder", (0.025, 0.04), (0.50, 0.00, 0.04), mass=0.1, rgba=(0.2, 0.4, 0.85, 1.0)),
    ObjectSpec("cube", "box", (0.025, 0.025, 0.025), (0.48, 0.20, 0.025), mass=0.08, rgba=(0.85, 0.2, 0.2, 1.0)),
    ObjectSpec("ball", "sphere", (0.03,), (0.45, -0.20, 0.03), mass=0.06, rgba=(0.2, 0.75, 0.3, 1.0)),
)


@dataclass(frozen=True)
class SimArmConfig:
    """The 6-DoF end effector standing in for the Flexiv arm: three slides (position servos with gravity
    feed-forward) and a ball wrist (rotational impedance), with the Flexiv NRT-style safety limits."""

    home_tcp_pose: tuple[float, ...] = (0.35, 0.0, 0.30) + PALM_DOWN_QUAT
    workspace_min: tuple[float, float, float] = (0.10, -0.50, 0.0)
    workspace_max: tuple[float, float, float] = (0.85, 0.50, 0.70)
    max_linear_speed_mps: float = 0.5
    max_angular_speed_radps: float = 1.0
    translational_stiffness_npm: float = 3000.0
    translational_damping_ratio: float = 1.0
    rotational_stiffness_nmprad: float = 60.0
    rotational_damping_nmsprad: float = 2.0
    carriage_mass_kg: float = 0.5
    wrist_mass_kg: float = 0.1
    wrist_armature_kgm2: float = 0.005


@dataclass(frozen=True)
class SimHandConfig:
    """Position servos on the 16 LEAP joints (the real hand runs current-limited position control)."""

    stiffness_nmprad: float = 4.0
    damping_ratio: float = 1.0
    max_torque_nm: float = JOINT_EFFORT_NM
    joint_damping_nmsprad: float = 0.05
    joint_armature_kgm2: float = 0.002
    home_joint_positions: tuple[float, ...] = (0.0,) * 16


@dataclass(frozen=True)
class SimRigConfig:
    hand_side: str = "right"
    physics_hz: float = 500.0
    camera_hz: float = 30.0
    tactile_hz: float = 100.0
    state_hz: float = 100.0  # hand and arm state
    image_width: int = 640
    image_height: int = 480
    camera_name: str = "main"
    camera_position: tuple[float, float, float] = (0.95, -0.40, 0.70)
    camera_look_at: tuple[float, float, float] = (0.45, 0.0, 0.08)
    camera_fovy_deg: float = 50.0
    camera_enabled: bool = True  # False: physics, tactile and state only (no rendering)
    depth_near_m: float = 0.05
    depth_far_m: float = 4.0  # depth beyond this reads 0 (no return)
    render_shadows: bool = False  # shadows double the colour pass on a software renderer
    objects: tuple[ObjectSpec, ...] = DEFAULT_OBJECTS
    object_position_jitter_m: float = 0.0  # uniform xy jitter of the initial object positions, drawn from `seed`
    realtime: bool = True  # threaded mode: pace physics to the wall clock (False: as fast as the CPU allows)
    # threaded, real time: behind the wall clock by more than a camera period, renders are shed; by more than this,
    # the sim clock slips (is re-anchored), so a sample's stamp is never further than this from its receipt
    realtime_max_lag_s: float = 0.02
    seed: int = 0
    taxel_sigma_m: float = 0.003  # Gaussian spread of a contact over the taxels
    contact_friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    table_friction: tuple[float, float, float] | None = None  # None: contact_friction (a low-friction table: lower)
    hinged_boxes: tuple[HingedBoxSpec, ...] = ()
    depth_noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    table_half_size: tuple[float, float, float] = (0.45, 0.65, 0.025)
    table_centre_xy: tuple[float, float] = (0.45, 0.0)
    camera_buffer_frames: int = 8
    sensor_buffer_samples: int = 256
    arm: SimArmConfig = field(default_factory=SimArmConfig)
    hand: SimHandConfig = field(default_factory=SimHandConfig)

    def __post_init__(self):
        if self.hand_side not in SIDES:
            raise ValueError(f"hand_side must be 'right' or 'left', got {self.hand_side!r}")
        for name in ("physics_hz", "camera_hz", "tactile_hz", "state_hz"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.physics_hz < 500:
            raise ValueError(f"physics_hz must be at least 500 for stable contacts, got {self.physics_hz}")
        for name in ("camera_hz", "tactile_hz", "state_hz"):
            if getattr(self, name) > self.physics_hz:
                raise ValueError(f"{name} ({getattr(self, name)}) cannot exceed physics_hz ({self.physics_hz})")
        if self.image_width <= 0 or self.image_height <= 0:
            raise ValueError(f"image size must be positive, got {self.image_width}x{self.image_height}")
        if not 0 < self.depth_near_m < self.depth_far_m:
            raise ValueError(f"need 0 < depth_near_m < depth_far_m, got {self.depth_near_m}, {self.depth_far_m}")
        names = [o.name for o in self.objects] + [b.name for b in self.hinged_boxes]
        if len(set(names)) != len(names):
            raise ValueError(f"object names must be unique, got {names}")
        if len(self.hand.home_joint_positions) != 16:
            raise ValueError("hand.home_joint_positions needs 16 values (joints '0'..'15')")
        if len(self.arm.home_tcp_pose) != 7:
            raise ValueError("arm.home_tcp_pose needs 7 values (x, y, z, qw, qx, qy, qz)")

    @property
    def timestep_s(self) -> float:
        return 1.0 / self.physics_hz

    @classmethod
    def from_dict(cls, values: dict) -> "SimRigConfig":
        """Build from plain data (YAML/TOML): lists become tuples, `arm`/`hand`/`objects` their dataclasses."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown SimRigConfig keys {sorted(unknown)}; valid keys: {sorted(known)}")
        kwargs = {}
        for key, value in values.items():
            if key == "arm":
                value = SimArmConfig(**{k: _tuple(v) for k, v in value.items()})
            elif key == "hand":
                value = SimHandConfig(**{k: _tuple(v) for k, v in value.items()})
            elif key == "objects":
                value = tuple(o if isinstance(o, ObjectSpec) else ObjectSpec(**{k: _tuple(v) for k, v in o.items()})
                              for o in value)
            elif key == "hinged_boxes":
                value = tuple(b if isinstance(b, HingedBoxSpec) else HingedBoxSpec(**{k: _tuple(v) for k, v in b.items()})
                              for b in value)
            elif key == "depth_noise" and isinstance(value, dict):
                value = DepthNoiseConfig(**value)
            kwargs[key] = _tuple(value)
        return cls(**kwargs)


def _tuple(value):
    return tuple(value) if isinstance(value, list) else value


def initial_object_positions(config: SimRigConfig) -> dict[str, np.ndarray]:
    """Initial object centres (base frame), with the configured xy jitter drawn deterministically from `seed`."""
    rng = np.random.default_rng(config.seed)
    out = {}
    for spec in config.objects:
        position = np.array(spec.position, dtype=float)
        if config.object_position_jitter_m > 0:
            position[:2] += rng.uniform(-config.object_position_jitter_m, config.object_position_jitter_m, 2)
        out[spec.name] = position
    return out
