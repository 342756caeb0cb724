"""Every constant of the viewer, the curation index and the quality checks, named once."""

from __future__ import annotations

from dataclasses import dataclass, field

from adaptac_collect.contract.summary import SUMMARY_ALIGNMENT_RATE_HZ

Rgba = tuple[int, int, int, int]


@dataclass(frozen=True)
class ViewColors:
    tcp_trajectory: Rgba = (255, 200, 40, 255)
    tcp_command_trajectory: Rgba = (120, 200, 255, 255)
    hand_command_ghost: Rgba = (90, 200, 255, 255)
    taxel_force: Rgba = (255, 70, 40, 255)
    net_force: Rgba = (255, 0, 200, 255)
    frustum: Rgba = (255, 255, 255, 255)
    uncoloured_point: tuple[int, int, int] = (160, 160, 160)  # a depth point without a matching colour frame
    operator_skeleton: Rgba = (60, 230, 120, 255)
    heatmap_nan: tuple[int, int, int] = (255, 0, 255)  # a taxel that reported NaN
    heatmap_invalid_pad: tuple[int, int, int] = (70, 70, 70)  # a pad flagged invalid (stale or malformed reading)
    # Heatmap colour ramp (low -> high normal force), interpolated linearly.
    heatmap_ramp: tuple[tuple[int, int, int], ...] = ((10, 10, 30), (80, 20, 120), (200, 50, 60), (250, 160, 30),
                                                      (255, 255, 190))


@dataclass(frozen=True)
class ViewConfig:
    application_id: str = "adaptac"
    log_timeline: str = "log_time"  # host receive time (epoch): the episode's own clock
    episode_timeline: str = "episode_time"  # seconds since the episode start: what `trim --start/--end` takes
    # The depth view: every n-th frame, every n-th pixel. Full-resolution raw depth at 30 Hz is ~1 GB a minute, which
    # Rerun then holds in memory; half resolution keeps the view sharp enough to judge a demo.
    depth_image_every: int = 2  # review needs depth at 15 Hz, not 30 (colour stays at full rate); --full-depth: all
    depth_image_stride: int = 2
    # The 3D point cloud back-projected from depth (coloured from the matching colour frame).
    pointcloud_rate_hz: float = 5.0
    pointcloud_stride: int = 4  # 2, 4 or 8 decode the JPEG directly at that reduction (fast)
    pointcloud_min_depth_m: float = 0.05
    pointcloud_max_depth_m: float = 3.0
    pointcloud_radius_m: float = 0.003
    color_depth_match_s: float = 0.02  # a colour frame this close in time to a depth frame is its partner
    image_batch_frames: int = 30  # images are sent to Rerun in batches while reading, so encoding overlaps reading
    frustum_image_plane_m: float = 0.15
    base_axes_length_m: float = 0.15
    tcp_axes_length_m: float = 0.06
    trajectory_radius_m: float = 0.002
    taxel_arrow_m_per_n: float = 0.01  # 1 N of taxel force is drawn 1 cm long
    taxel_arrow_radius_m: float = 0.0008
    net_force_arrow_m_per_n: float = 0.01
    net_force_arrow_radius_m: float = 0.002
    heatmap_full_scale_n: float = 3.0  # a taxel's normal force drawn at the top of the colour ramp
    keypoint_radius_m: float = 0.004
    keypoint_radius_px: float = 3.0
    web_port: int = 9090
    grpc_port: int = 9876
    server_memory_limit: str = "4GiB"  # what the gRPC server buffers for late-joining (web) viewers
    live_flush_timeout_s: float = 30.0  # how long to wait for a live viewer to take an episode's data
    colors: ViewColors = field(default_factory=ViewColors)

    def __post_init__(self):
        for name in ("depth_image_every", "depth_image_stride", "pointcloud_stride", "image_batch_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.pointcloud_rate_hz <= 0:
            raise ValueError(f"pointcloud_rate_hz must be positive, got {self.pointcloud_rate_hz}")


@dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the automatic quality checks (each flag names the threshold it crossed)."""

    min_duration_s: float = 2.0
    gap_periods: float = 3.0  # a stream gap: no message for this many nominal periods ...
    min_gap_s: float = 0.1  # ... and at least this long
    max_stamp_skew_ms: float = 200.0  # host receive time - device stamp
    # Nearest-sample skew when aligned at the policy rate: beyond half a policy step a dataset pairs the wrong frames.
    max_align_skew_ms: float = 500.0 / SUMMARY_ALIGNMENT_RATE_HZ
    max_tracking_loss_ratio: float = 0.2
    # PaXini GEN1 range: normal 0..25.5 N, shear -12.8..12.7 N (0.1 N counts); a reading at the rail is clipped.
    saturation_normal_n: float = 25.4
    saturation_shear_n: float = 12.7
    max_saturated_frame_ratio: float = 0.01
    # Idle detection on the commanded motion (hand joints and TCP), in bins of activity_bin_s.
    activity_bin_s: float = 0.1
    idle_joint_speed_radps: float = 0.05
    idle_tcp_speed_mps: float = 0.005
    min_idle_s: float = 1.0  # idle spans shorter than this at either end are not flagged
    trim_margin_s: float = 0.25  # a suggested trim keeps this much of the idle span
    force_profile_rate_hz: float = 5.0  # the stored per-episode force profile (for the report)


@dataclass(frozen=True)
class IndexConfig:
    filename: str = "adaptac_index.sqlite"
    busy_timeout_s: float = 60.0  # a writer waits this long for another process's transaction
    hash_block_bytes: int = 4 * 1024 * 1024
    episode_glob: str = "*.mcap"
    quality: QualityConfig = field(default_factory=QualityConfig)
