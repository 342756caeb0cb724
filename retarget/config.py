"""Every constant of the retarget package, as dataclasses (one place, named once).

Defaults follow dex-retargeting 0.5.0's LEAP configs and the DexPilot paper (see docs/TELEOP facts): scaling 1.6,
low-pass alpha 0.2, DexPilot projection 3 cm on / 5 cm off, weights 1 / 200 / 400, wrist-vector weight 10.

`from_dict(cls, mapping)` builds any of these from plain data (e.g. a parsed YAML file) and rejects unknown keys, so a
typo in a config file is an error rather than a silently ignored setting.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

HAND_SIDES = ("right", "left")
RETARGET_MODES = ("dexpilot", "vector", "position")

# MediaPipe landmark indices (same order as HaMeR / OpenPose): 0 wrist, then 4 per finger base -> tip.
WRIST = 0
THUMB_TIP, INDEX_TIP, MIDDLE_TIP, RING_TIP, PINKY_TIP = 4, 8, 12, 16, 20
INDEX_MCP, MIDDLE_MCP = 5, 9
NUM_KEYPOINTS = 21

# Official MediaPipe hand landmarker model (float16, v1); sha256 starts fbc2a300 ... ends 07cde1.
HAND_LANDMARKER_URL = (
    "https://storage.googleapis.com/mediapipe-models/hand_landmarker/hand_landmarker/float16/1/hand_landmarker.task"
)
HAND_LANDMARKER_ENV_VAR = "ADAPTAC_HAND_LANDMARKER"
HAND_LANDMARKER_DEFAULT_PATH = Path("~/.cache/adaptac/hand_landmarker.task")


@dataclass
class SolverConfig:
    """nlopt SLSQP settings of the online (per-frame) solve."""

    # dex-retargeting uses 1e-6 (Vector/DexPilot) and 1e-5 (Position). 3e-6 measured on the shared sequence: 16%
    # fewer evaluations than 1e-6 and still a lower DexPilot cost and tip-vector error than dex-retargeting.
    ftol_abs: float = 3e-6
    max_evaluations: int = 200  # bounded so one bad frame cannot stall the teleop loop


@dataclass
class BatchSolverConfig:
    """Vectorised Levenberg-Marquardt (IRLS for the Huber loss) of the offline path.

    Frames are cut into chunks solved side by side; within a chunk each frame is warm-started from its predecessor
    (a "wavefront" over the chunks), then a few Jacobi sweeps over the whole sequence make every frame's regulariser
    anchor its predecessor's final value, as online.
    """

    chunk_length: int = 16  # frames per chunk: fewer sequential steps vs. more cold-started chunk heads
    first_frame_iterations: int = 60  # LM iterations for chunk heads started from the initial pose
    warm_frame_iterations: int = 10  # LM iterations for warm-started frames
    max_polish_sweeps: int = 25  # Jacobi sweeps over the sequence after the wavefront
    step_tolerance: float = 1e-5  # rad: an accepted step whose largest joint change is below this has converged
    # Objective units: a (predicted or achieved) decrease below this has converged (as the online SLSQP's ftol_abs).
    decrease_tolerance: float = 1e-6
    # LM damping relative to the Gauss-Newton Hessian diagonal. Gauss-Newton ignores FK curvature, which dominates
    # along each finger's redundant direction (4 joints, 3-D tip), so the damping never drops below min_damping.
    initial_damping: float = 3e-2
    damping_increase: float = 4.0
    damping_decrease: float = 2.0
    min_damping: float = 3e-3
    max_damping: float = 1e6
    bound_tolerance: float = 1e-9  # rad: a joint this close to a limit counts as on it (active set)


@dataclass
class DexPilotConfig:
    """DexPilot cost (Handa et al. 2020) as implemented by dex-retargeting, with the regulariser in the value too."""

    wrist_link: str = "base"
    # Robot tip links in finger order; the first one is the thumb (the S1 "primary" pairs are all thumb <-> finger).
    fingertip_links: tuple[str, ...] = ("thumb_tip_head", "index_tip_head", "middle_tip_head", "ring_tip_head")
    # MediaPipe landmark of each fingertip link above, and of the wrist link.
    human_fingertip_indices: tuple[int, ...] = (THUMB_TIP, INDEX_TIP, MIDDLE_TIP, RING_TIP)
    human_wrist_index: int = WRIST
    scaling: float = 1.6  # robot hand is ~1.6x a human hand (dex-retargeting LEAP YAML)
    project_dist: float = 0.03  # m: thumb-finger pair enters S1 below this human distance
    escape_dist: float = 0.05  # m: and leaves S1 above this one (hysteresis)
    s2_project_dist: float = 0.03  # m: finger-finger pair joins S2 when both are in S1 and closer than this
    eta1: float = 1e-4  # m: S1 target length (tips touch)
    eta2: float = 3e-2  # m: S2 target length (pinching fingers stay 3 cm apart)
    weight_normal: float = 1.0
    weight_s1: float = 200.0
    weight_s2: float = 400.0
    # dex-retargeting weighs the 4 wrist->tip vectors (len_proj + num_fingers) = 10: keeps the overall hand shape
    # when fingertip-pair directions are noisy.
    weight_wrist: float = 10.0
    huber_delta: float = 0.03  # m: SmoothL1 beta on each vector's error norm
    norm_delta: float = 4e-3  # weight of ||q - q_prev||^2 (part of the objective value here, not only the gradient)


@dataclass
class VectorConfig:
    """Wrist -> fingertip vectors (dex-retargeting `leap_hand_right.yml` teleop config)."""

    origin_links: tuple[str, ...] = ("base", "base", "base", "base")
    task_links: tuple[str, ...] = ("thumb_tip_head", "index_tip_head", "middle_tip_head", "ring_tip_head")
    human_origin_indices: tuple[int, ...] = (WRIST, WRIST, WRIST, WRIST)
    human_task_indices: tuple[int, ...] = (THUMB_TIP, INDEX_TIP, MIDDLE_TIP, RING_TIP)
    scaling: float = 1.6
    huber_delta: float = 0.02
    norm_delta: float = 4e-3


@dataclass
class PositionConfig:
    """Link positions in the wrist frame (dex-retargeting's offline config: tips plus the four DIP links).

    The base is fixed here (no floating dummy joint), so targets are scaled human positions relative to the wrist.
    """

    links: tuple[str, ...] = (
        "thumb_tip_head", "index_tip_head", "middle_tip_head", "ring_tip_head",
        "thumb_dip", "dip", "dip_2", "dip_3",
    )  # fmt: skip
    human_indices: tuple[int, ...] = (4, 8, 12, 16, 2, 6, 10, 14)
    scaling: float = 1.6
    huber_delta: float = 0.02
    norm_delta: float = 4e-3


@dataclass
class RetargetConfig:
    side: str = "right"
    mode: str = "dexpilot"
    low_pass_alpha: float = 0.2  # y += alpha (x - y); smaller = smoother but laggier (dex-retargeting LEAP: 0.2)
    # Warm start of the first frame and the pose held before any valid frame: "midpoint" of the joint limits
    # (dex-retargeting's choice) or "open" (all joints 0 = flat hand, clamped into the limits).
    initial_pose: str = "midpoint"
    solver: SolverConfig = field(default_factory=SolverConfig)
    batch: BatchSolverConfig = field(default_factory=BatchSolverConfig)
    dexpilot: DexPilotConfig = field(default_factory=DexPilotConfig)
    vector: VectorConfig = field(default_factory=VectorConfig)
    position: PositionConfig = field(default_factory=PositionConfig)
    # A tracked frame whose keypoints span less than this (m, wrist to farthest keypoint) is a detector glitch.
    min_hand_extent: float = 0.03
    max_hand_extent: float = 0.40

    def __post_init__(self):
        if self.side not in HAND_SIDES:
            raise ValueError(f"RetargetConfig.side must be one of {HAND_SIDES}, got {self.side!r}")
        if self.mode not in RETARGET_MODES:
            raise ValueError(f"RetargetConfig.mode must be one of {RETARGET_MODES}, got {self.mode!r}")
        if not 0.0 < self.low_pass_alpha <= 1.0:
            raise ValueError(f"low_pass_alpha must be in (0, 1] (1 = no filtering), got {self.low_pass_alpha}")
        if self.initial_pose not in ("midpoint", "open"):
            raise ValueError(f"initial_pose must be 'midpoint' or 'open', got {self.initial_pose!r}")


@dataclass
class TrackerProcessConfig:
    """MediaPipe in a process of its own (`MediaPipeConfig.process`): frames go to it through shared memory, the
    hands it finds come back. No thread of the teleop process can then hold MediaPipe up waiting for the GIL."""

    # None: on wherever os.memfd_create exists (Linux), off elsewhere; false: MediaPipe in the teleop process
    # (its tracker thread). Figures for both: BENCHMARKS.md, "Teleop tracking rate".
    enabled: bool | None = None
    # Frames handed over before the first answer is awaited: with 2 the next frame waits in shared memory while
    # MediaPipe runs, so it never waits for the teleop process between frames.
    frames_in_flight: int = 2
    start_timeout_s: float = 60.0  # starting the process and loading the model (a cold disk, a loaded machine)
    frame_timeout_s: float = 5.0  # no answer for a frame within this: the process is hung, tracking fails
    close_timeout_s: float = 5.0  # to exit when asked, before it is killed

    def __post_init__(self):
        if self.frames_in_flight < 1:
            raise ValueError(f"mediapipe.process.frames_in_flight must be at least 1, got {self.frames_in_flight}")
        for name in ("start_timeout_s", "frame_timeout_s", "close_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"mediapipe.process.{name} must be > 0 seconds, got {getattr(self, name)}")


@dataclass
class MediaPipeConfig:
    model_path: str | None = None  # else $ADAPTAC_HAND_LANDMARKER, else ~/.cache/adaptac/hand_landmarker.task
    # One hand: MediaPipe then runs its palm detector only when it has lost the hand (with 2 it detects on every
    # frame that shows fewer than two hands: 2.5x slower, measured). When the one hand it tracks is the other side,
    # a two-hand landmarker takes over until the requested side is found alone again (`two_hand_fallback`).
    num_hands: int = 1
    two_hand_fallback: bool = True
    # dex-retargeting uses 0.8 for detection and tracking; presence keeps MediaPipe's default.
    min_hand_detection_confidence: float = 0.8
    min_hand_presence_confidence: float = 0.5
    min_tracking_confidence: float = 0.8
    # MediaPipe Tasks >= 0.10.15 labels the hand as it appears in a non-mirrored image (measured: the shared
    # right-hand video is labelled "Right" on 621/621 frames). Set True for a horizontally flipped (selfie) feed.
    input_is_mirrored: bool = False
    # The CPU MediaPipe's own threads run on (-1: the last one this process may use; None: wherever the scheduler
    # puts them). Its graph hands every frame from thread to thread; on a 2-core machine whose other core is busy
    # (decoding, retargeting, recording) each hand-off waited for a core, and one CPU makes them immediate:
    # teleop end to end 0.91-0.96 of MediaPipe alone with it, 0.81-0.86 without (BENCHMARKS.md, "Teleop tracking
    # rate"). Linux only (elsewhere ignored).
    graph_cpu: int | None = -1
    process: TrackerProcessConfig = field(default_factory=TrackerProcessConfig)


@dataclass
class HamerConfig:
    checkpoint_path: str | None = None  # else HaMeR's DEFAULT_CHECKPOINT (from its fetch_demo_data.sh)
    device: str = "cuda"  # falls back to cpu when CUDA is unavailable
    box_rescale_factor: float = 2.0  # HaMeR demo crops the hand box enlarged 2x
    box_padding: float = 0.1  # fraction of the MediaPipe keypoint box added on each side before HaMeR's rescale


@dataclass
class WristPoseConfig:
    """How the wrist pose in the camera frame is estimated."""

    # Without intrinsics a pinhole with this horizontal field of view is assumed (typical webcam: ~60-70 deg).
    default_horizontal_fov_deg: float = 65.0
    # Scale applied to the tracker's metric 3D landmarks before PnP: MediaPipe assumes an average adult hand;
    # set the operator's hand size relative to it (e.g. 1.1 for a large hand) for a better depth estimate.
    hand_size_scale: float = 1.0
    depth_window_px: int = 5  # median over this square around the wrist pixel ignores holes and edges
    min_valid_depth_m: float = 0.1
    max_valid_depth_m: float = 3.0


@dataclass
class TrackerConfig:
    backend: str = "mediapipe"  # "mediapipe" | "hamer"
    side: str = "right"
    keep_image: bool = False  # attach the tracked image to each OperatorHandFrame (costs memory)
    mediapipe: MediaPipeConfig = field(default_factory=MediaPipeConfig)
    hamer: HamerConfig = field(default_factory=HamerConfig)
    wrist_pose: WristPoseConfig = field(default_factory=WristPoseConfig)

    def __post_init__(self):
        if self.side not in HAND_SIDES:
            raise ValueError(f"TrackerConfig.side must be one of {HAND_SIDES}, got {self.side!r}")
        if self.backend not in ("mediapipe", "hamer"):
            raise ValueError(f"TrackerConfig.backend must be 'mediapipe' or 'hamer', got {self.backend!r}")


@dataclass
class WristFilterConfig:
    """Steadies the tracked wrist pose before it drives the arm: a One Euro filter (Casiez et al., CHI 2012: little
    smoothing when the hand moves fast, strong smoothing when it is still) and rejection of position jumps no hand
    makes (a depth reading off the hand, a tracker glitch)."""

    enabled: bool = True
    min_cutoff_hz: float = 1.0  # position cutoff of a still hand
    beta: float = 1.0  # cutoff rise per m/s of wrist speed
    derivative_cutoff_hz: float = 1.0
    # A monocular fit's depth (camera z) is several times noisier than its image-plane position (measured on the
    # shared video: 15 mm std of a still hand's depth against ~2 mm laterally): a lower cutoff on that axis.
    # 0.1 Hz (a 1.6 s time constant): the arm follows a monocular depth only slowly; an RGB-D camera's depth gets
    # the full cutoff (benchmarks/retarget.py measures jitter and time on the workspace limit).
    monocular_depth_min_cutoff_hz: float = 0.1
    monocular_depth_beta: float = 0.0  # its noise would raise the cutoff as if the hand moved
    rotation_min_cutoff_hz: float = 1.0
    rotation_beta: float = 0.5  # per rad/s
    # A new position farther from the filtered one than this speed allows (plus the margin) is rejected: the arm
    # holds. After `max_rejected_frames` in a row the hand really is there: the filter starts over at it.
    outlier_speed_m_s: float = 3.0
    outlier_margin_m: float = 0.05
    max_rejected_frames: int = 5
    # A gap this long between tracked frames (the hand was lost) starts the filter over at the next frame, where
    # the clutch re-anchors: no slow glide from where the hand was.
    restart_after_gap_s: float = 0.3

    def __post_init__(self):
        for name in ("restart_after_gap_s", "min_cutoff_hz", "derivative_cutoff_hz", "monocular_depth_min_cutoff_hz",
                     "rotation_min_cutoff_hz", "outlier_speed_m_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"WristFilterConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.beta < 0 or self.monocular_depth_beta < 0 or self.rotation_beta < 0 or self.outlier_margin_m < 0 or self.max_rejected_frames < 0:
            raise ValueError("WristFilterConfig: beta, rotation_beta, outlier_margin_m and max_rejected_frames must "
                             "be >= 0")


@dataclass
class WristToArmConfig:
    """Operator wrist (camera frame) -> TCP target (robot base frame)."""

    # Calibration: camera pose in the robot base frame, row-major 4x4.
    base_from_camera: tuple[tuple[float, ...], ...] = (
        (1.0, 0.0, 0.0, 0.0),
        (0.0, 1.0, 0.0, 0.0),
        (0.0, 0.0, 1.0, 0.0),
        (0.0, 0.0, 0.0, 1.0),
    )
    position_scale: float = 1.0  # robot translation per metre of operator wrist translation
    position_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, added in the base frame
    # Relative (clutch) mode: target = TCP at engage + scaled wrist motion since engage. Absolute mode maps the wrist
    # pose straight through the calibration (for a calibrated, co-located operator).
    relative: bool = True
    # On re-acquiring the hand after a tracking loss, re-anchor the clutch so the arm does not jump to where the hand
    # moved while unseen.
    reanchor_after_tracking_loss: bool = True
    workspace_min: tuple[float, float, float] = (0.25, -0.45, 0.05)  # m, base frame (Rizon 4 reach is 0.78 m)
    workspace_max: tuple[float, float, float] = (0.75, 0.45, 0.65)
    # Per-axis limits on the commanded TCP, per control tick: the box guarantee is exact per axis.
    max_linear_velocity: float = 0.25  # m/s
    max_linear_acceleration: float = 1.0  # m/s^2
    max_angular_velocity: float = 1.0  # rad/s (norm of the angular velocity)
    max_angular_acceleration: float = 4.0  # rad/s^2
    control_dt: float = 1.0 / 30.0  # s, default tick (REAL-ROBO runs the arm at 30 Hz)

    def __post_init__(self):
        lo, hi = self.workspace_min, self.workspace_max
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"workspace_min {lo} must be below workspace_max {hi} on every axis")
        for name in ("max_linear_velocity", "max_linear_acceleration", "max_angular_velocity",
                     "max_angular_acceleration", "control_dt", "position_scale"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise ValueError(f"WristToArmConfig.{name} must be > 0, got {getattr(self, name)}")


def from_dict(cls, data: typing.Mapping | None):
    """Build dataclass `cls` from nested plain data; unknown keys raise a ValueError naming them."""
    if data is None:
        return cls()
    if not isinstance(data, typing.Mapping):
        raise TypeError(f"{cls.__name__} config must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {unknown}; valid keys: {sorted(names)}")
    kwargs = {}
    for key, value in data.items():
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_dict(hint, value)
        elif typing.get_origin(hint) is tuple and isinstance(value, list):
            kwargs[key] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def load_yaml(cls, path: str | Path):
    """Load dataclass `cls` from a YAML file (top-level mapping)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    return from_dict(cls, yaml.safe_load(path.read_text()) or {})
