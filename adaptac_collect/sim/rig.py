"""The simulated rig: LEAP hand on a 6-DoF end effector over a table with objects, an RGB-D camera and 8 tactile pads.

Two ways to run it:
- lockstep (no person in the loop): `rig.use_lockstep()`, then `rig.advance(seconds)` / `rig.advance_to(sim_ns)`
  step synchronously in the caller's thread and publish the samples that fall due, stamped `rig.now_ns()` =
  `rig.start_ns + sim_time_ns` (host and device stamps alike): deterministic, every stream at exactly its rate, as
  fast as the CPU allows.
- threaded (a person in the loop): `rig.start()` (or any device's `start()`) runs physics in a background thread
  paced to the wall clock; device reads block until the next sample; `rig.close()` stops it and further reads raise
  DeviceDisconnected. When the CPU cannot keep up it first sheds camera renders, then lets the sim clock slip
  (re-anchors it on the wall clock), so stamps never drift apart; `stats()` reports both.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first `import mujoco`

import math  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from adaptac_collect.clock import now_ns  # noqa: E402
from adaptac_collect.devices.base import (  # noqa: E402
    ArmState,
    CameraIntrinsics,
    DeviceDisconnected,
    HandState,
    RGBDFrame,
    TactileFrame,
)
from adaptac_collect.sim.config import SimRigConfig  # noqa: E402
from adaptac_collect.sim.depth_noise import apply_depth_noise  # noqa: E402
from adaptac_collect.sim.devices import SimArm, SimCamera, SimHand, SimTactile  # noqa: E402
from adaptac_collect.sim.render import RGBDRenderer  # noqa: E402
from adaptac_collect.sim.scene import HAND_PREFIX, SceneIndex, build_scene_xml  # noqa: E402
from adaptac_collect.sim.tactile import PadForceSensor  # noqa: E402
from retarget.tactile_layout import NUM_PADS, PAD_NAMES  # noqa: E402
from retarget.hand_model import LeapHandModel  # noqa: E402

NS_PER_S = 1_000_000_000
THREAD_JOIN_TIMEOUT_S = 5.0
PACING_SLEEP_MAX_S = 0.005  # longest nap of the paced physics thread before it re-checks the clock
# OpenGL camera (x right, y up, looking along -z) -> OpenCV optical frame (x right, y down, looking along +z).
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


class _Stream:
    """Publishes at `rate_hz` on the simulation clock: sample k falls due at the first step at or after k / rate."""

    def __init__(self, rate_hz: float):
        self.period_ns = NS_PER_S / rate_hz
        self.k = 1

    def due(self, sim_ns: int) -> bool:
        if sim_ns >= round(self.k * self.period_ns):
            self.k += 1
            return True
        return False


class SimRig:
    def __init__(self, config: SimRigConfig | None = None):
        self.config = cfg = config or SimRigConfig()
        self.hand_model = LeapHandModel(cfg.hand_side)
        self.scene_xml = build_scene_xml(cfg, self.hand_model)
        self.model = mujoco.MjModel.from_xml_string(self.scene_xml)
        self._dt_ns = int(round(NS_PER_S / cfg.physics_hz))
        self.model.opt.timestep = self._dt_ns / NS_PER_S  # the step is an exact number of nanoseconds
        self.data = mujoco.MjData(self.model)
        self.index = SceneIndex.build(self.model, cfg)
        mounts = self.hand_model.pad_mounts()
        self._pads = PadForceSensor(self.model, self.index.pad_geoms, [mounts[p][1] for p in PAD_NAMES],
                                    cfg.taxel_sigma_m)
        self._hand_geom = np.isin(self.model.geom_bodyid, self.index.hand_bodies)

        self._lock = threading.RLock()  # guards model/data between the physics thread and callers
        self._cmd_lock = threading.Lock()
        self._sim_ns = 0  # simulation clock; never rewinds (reset() restores the state, not the clock)
        self._frame_index = 0
        self._streams = {name: _Stream(rate) for name, rate in
                         (("camera", cfg.camera_hz), ("tactile", cfg.tactile_hz), ("state", cfg.state_hz))}
        self._f6 = np.zeros(6)
        self._quat_err = np.zeros(3)
        self._mode: str | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._thread_error: BaseException | None = None
        self._renderer: RGBDRenderer | None = None
        self._render_count = 0
        self._render_seconds = 0.0
        self._rtf_wall_s = (0.0, 0.0)
        self._rtf_sim_ns = (0, 0)
        self._lockstep_wall_s = 0.0  # wall time spent stepping in lockstep (waits between advances excluded)
        self._renders_shed = 0  # threaded: camera frames not rendered because physics ran late
        self._clock_slips = 0  # threaded: times the sim clock was re-anchored because it fell too far behind
        self._slipped_s = 0.0
        self._lag_s = 0.0  # threaded: how far the sim clock is behind the wall clock now

        self.reset()
        self.start_ns = now_ns()
        self.camera = SimCamera(self, cfg.camera_name, self._intrinsics(), self._base_from_camera(),
                                cfg.camera_buffer_frames)
        self.tactile = SimTactile(self, cfg.sensor_buffer_samples)
        self.hand = SimHand(self, self.hand_model.joint_names, cfg.sensor_buffer_samples)
        self.arm = SimArm(self, cfg.sensor_buffer_samples)
        self._devices = (self.camera, self.tactile, self.hand, self.arm)

    # -- state ---------------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to the home pose with the objects at their initial positions (the sim clock keeps running)."""
        cfg, idx, d = self.config, self.index, self.data
        with self._lock:
            mujoco.mj_resetData(self.model, d)
            home = np.asarray(cfg.arm.home_tcp_pose, dtype=float)
            home_q = self.hand_model.clamp(np.asarray(cfg.hand.home_joint_positions, dtype=float))
            d.qpos[idx.arm_slide_qpos] = home[:3]
            d.qpos[idx.wrist_qpos:idx.wrist_qpos + 4] = home[3:] / np.linalg.norm(home[3:])
            d.qpos[idx.hand_qpos] = home_q
            with self._cmd_lock:
                self._hand_target = home_q.copy()
                self._tcp_target = self._safe_pose(home)
            self._sp_pos = self._tcp_target[:3].copy()
            self._sp_quat = self._tcp_target[3:].copy()
            d.ctrl[idx.arm_actuators] = self._sp_pos
            d.ctrl[idx.hand_actuators] = home_q
            mujoco.mj_forward(self.model, d)

    @property
    def sim_time_ns(self) -> int:
        return self._sim_ns

    def now_ns(self) -> int:
        """The rig's clock on the process timeline: what a sample published now is stamped with."""
        return self.start_ns + self._sim_ns

    def use_lockstep(self) -> None:
        """Commit to lockstep: device `start()` calls then leave the physics to `advance()` (no thread)."""
        if self._mode == "threaded":
            raise RuntimeError("SimRig already runs its own physics thread; create a new SimRig for lockstep use")
        self._mode = "lockstep"

    def published_total(self) -> int:
        """Samples published so far, over all devices."""
        return sum(device.published for device in self._devices)

    def pending(self) -> int:
        """Samples published and not read yet, over all devices (a lockstep driver waits for 0 before stepping)."""
        return sum(device.pending() for device in self._devices)

    @property
    def mode(self) -> str | None:
        """None (not run yet), "lockstep" or "threaded"."""
        return self._mode

    # -- commands ------------------------------------------------------------------------------------------------------
    def set_hand_target(self, joint_positions) -> np.ndarray:
        q = np.asarray(joint_positions, dtype=float)
        if q.shape != (16,) or not np.all(np.isfinite(q)):
            raise ValueError(f"hand command must be 16 finite joint positions (rad, joints '0'..'15'), got {q!r}")
        q = self.hand_model.clamp(q)
        with self._cmd_lock:
            self._hand_target = q
        return q

    def set_tcp_target(self, tcp_pose) -> np.ndarray:
        pose = np.asarray(tcp_pose, dtype=float)
        if pose.shape != (7,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"TCP command must be 7 finite values (x, y, z, qw, qx, qy, qz), got {pose!r}")
        safe = self._safe_pose(pose)
        with self._cmd_lock:
            self._tcp_target = safe
        return safe

    def _safe_pose(self, pose: np.ndarray) -> np.ndarray:
        norm = np.linalg.norm(pose[3:])
        if norm < 1e-6:
            raise ValueError(f"TCP command quaternion has (near) zero norm: {pose[3:]}; send a unit (qw, qx, qy, qz)")
        arm = self.config.arm
        out = pose.copy()
        out[:3] = np.clip(out[:3], arm.workspace_min, arm.workspace_max)  # safety: stay in the workspace box
        out[3:] /= norm
        return out

    # -- physics -------------------------------------------------------------------------------------------------------
    def _control(self) -> None:
        """Rate-limit the TCP setpoint, set the servo targets and the gravity feed-forward; after mj_step1."""
        cfg, idx, d = self.config, self.index, self.data
        dt = self._dt_ns / NS_PER_S
        with self._cmd_lock:
            target, hand_q = self._tcp_target, self._hand_target
        delta = target[:3] - self._sp_pos
        dist = math.sqrt(float(delta @ delta))
        max_step = cfg.arm.max_linear_speed_mps * dt
        self._sp_pos = target[:3].copy() if dist <= max_step else self._sp_pos + delta * (max_step / dist)
        err = self._quat_err
        mujoco.mju_subQuat(err, target[3:], self._sp_quat)
        angle = math.sqrt(float(err @ err))
        max_turn = cfg.arm.max_angular_speed_radps * dt
        if angle <= max_turn:
            self._sp_quat = target[3:].copy()
        else:
            mujoco.mju_quatIntegrate(self._sp_quat, err / angle, max_turn)
            mujoco.mju_normalize4(self._sp_quat)
        d.ctrl[idx.arm_actuators] = self._sp_pos
        d.ctrl[idx.hand_actuators] = hand_q
        # The stand-in arm holds itself and the hand up (as the real arm's controller does): gravity and Coriolis
        # feed-forward on its joints, plus a rotational spring on the wrist pulling towards the setpoint.
        d.qfrc_applied[idx.arm_slide_dof] = d.qfrc_bias[idx.arm_slide_dof]
        mujoco.mju_subQuat(err, self._sp_quat, d.qpos[idx.wrist_qpos:idx.wrist_qpos + 4])
        w = slice(idx.wrist_dof, idx.wrist_dof + 3)
        d.qfrc_applied[w] = cfg.arm.rotational_stiffness_nmprad * err + d.qfrc_bias[w]

    def _step_and_publish(self) -> None:
        mujoco.mj_step1(self.model, self.data)
        self._control()
        mujoco.mj_step2(self.model, self.data)
        self._sim_ns += self._dt_ns
        if self._streams["state"].due(self._sim_ns):
            self._publish_state()
        if self._streams["tactile"].due(self._sim_ns):
            self._publish_tactile()
        if self._streams["camera"].due(self._sim_ns) and self.config.camera_enabled:
            if self._lag_s > self._stream_period_s("camera"):
                self._renders_shed += 1  # threaded and late: the render is what can be shed, physics is not
            else:
                self._publish_camera()

    def _stream_period_s(self, name: str) -> float:
        return self._streams[name].period_ns / NS_PER_S

    def _stamps(self) -> tuple[int, int]:
        device = self.start_ns + self._sim_ns
        return (now_ns() if self._mode == "threaded" else device), device

    def _publish_state(self) -> None:
        idx, d = self.index, self.data
        host, device = self._stamps()
        self.hand._buffer.put(HandState(
            position=d.qpos[idx.hand_qpos].copy(), velocity=d.qvel[idx.hand_dof].copy(),
            effort=d.actuator_force[idx.hand_actuators].copy(), host_time_ns=host, device_time_ns=device))
        self.arm._buffer.put(ArmState(
            tcp_pose=self.tcp_pose(),
            joint_positions=np.concatenate([d.qpos[idx.arm_slide_qpos], d.qpos[idx.wrist_qpos:idx.wrist_qpos + 4]]),
            external_wrench=self.external_wrench(), host_time_ns=host, device_time_ns=device))

    def _publish_tactile(self) -> None:
        host, device = self._stamps()
        self.tactile._buffer.put(TactileFrame(forces=self._pads.measure(self.data), valid=np.ones(NUM_PADS, bool),
                                              host_time_ns=host, device_time_ns=device))

    def _publish_camera(self) -> None:
        if self._renderer is None:
            self._renderer = self._make_renderer()
        t0 = time.perf_counter()
        colour, depth = self._renderer.render(self.data)
        depth = apply_depth_noise(depth, colour, self.config.depth_noise, self.config.seed, self._frame_index)
        self._render_seconds += time.perf_counter() - t0
        self._render_count += 1
        host, device = self._stamps()
        self.camera._buffer.put(RGBDFrame(color=colour, depth=depth, host_time_ns=host, device_time_ns=device,
                                          frame_index=self._frame_index))
        self._frame_index += 1

    def _make_renderer(self) -> RGBDRenderer:
        cfg = self.config
        return RGBDRenderer(self.model, self.index.camera, cfg.image_width, cfg.image_height, cfg.render_shadows)

    # -- lockstep ------------------------------------------------------------------------------------------------------
    def advance(self, seconds: float) -> None:
        """Step `seconds` of simulated time in this thread, publishing every sample that falls due."""
        if self._closed:
            raise DeviceDisconnected("SimRig is closed; create a new SimRig")
        if self._mode == "threaded":
            raise RuntimeError("SimRig runs its own physics thread (start() was called); advance() is for lockstep "
                               "use: create a rig and call advance() without start()")
        if seconds < 0:
            raise ValueError(f"advance() needs a non-negative duration, got {seconds}")
        self._step_lockstep(int(round(seconds * NS_PER_S / self._dt_ns)))

    def advance_to(self, sim_ns: int) -> None:
        """Step until the sim clock reaches `sim_ns`: the first physics step at or after it (an absolute schedule:
        no rounding error accumulates over many calls)."""
        if self._closed:
            raise DeviceDisconnected("SimRig is closed; create a new SimRig")
        self._step_lockstep(max(0, -(-int(sim_ns) // self._dt_ns) - self._sim_ns // self._dt_ns))

    def _step_lockstep(self, steps: int) -> None:
        if self._mode == "threaded":
            raise RuntimeError("SimRig runs its own physics thread (start() was called); advance() is for lockstep "
                               "use: create a rig and call advance() without start()")
        self._mode = "lockstep"
        wall0, sim0 = time.perf_counter(), self._sim_ns
        with self._lock:
            for _ in range(steps):
                self._step_and_publish()
        # real-time factor over the whole lockstep run (since the first advance), not only this call
        if self._rtf_sim_ns == (0, 0):
            self._rtf_wall_s, self._rtf_sim_ns = (wall0, wall0), (sim0, sim0)
        self._lockstep_wall_s += time.perf_counter() - wall0
        self._rtf_wall_s = (self._rtf_wall_s[0], self._rtf_wall_s[0] + self._lockstep_wall_s)
        self._rtf_sim_ns = (self._rtf_sim_ns[0], self._sim_ns)

    # -- threaded ------------------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Run physics in a background thread paced to real time (config.realtime). Idempotent."""
        if self._closed:
            raise DeviceDisconnected("SimRig is closed; create a new SimRig")
        if self._thread is not None:
            return
        if self._renderer is not None:  # made by lockstep use in this thread; the physics thread makes its own
            self._renderer.close()
            self._renderer = None
        # Map the sim clock onto the process clock from here on, so device stamps track host stamps.
        self.start_ns = now_ns() - self._sim_ns
        self._mode = "threaded"
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(ready,), name="sim-rig-physics", daemon=True)
        self._thread.start()
        ready.wait(timeout=THREAD_JOIN_TIMEOUT_S)
        if self._thread_error is not None:
            raise RuntimeError(f"sim rig physics thread failed to start: {self._thread_error!r}")

    def _run(self, ready: threading.Event) -> None:
        try:
            if self.config.camera_enabled:
                self._renderer = self._make_renderer()  # EGL contexts are thread-bound: create it here
                self._renderer.render(self.data)  # the first render is slow (context warm-up): not on the clock
            # Anchor the sim clock when stepping really begins (renderer creation takes ~0.1 s), so device stamps
            # equal host stamps while the rig keeps real time.
            self.start_ns = now_ns() - self._sim_ns
            ready.set()
            wall0, sim0 = time.perf_counter(), self._sim_ns
            self._rtf_wall_s, self._rtf_sim_ns = (wall0, wall0), (sim0, sim0)
            anchor_wall, anchor_sim = wall0, sim0  # the wall time the sim clock is pinned to
            max_lag_s = self.config.realtime_max_lag_s
            while not self._stop.is_set():
                if self.config.realtime:
                    ahead_s = (self._sim_ns - anchor_sim) / NS_PER_S - (time.perf_counter() - anchor_wall)
                    if ahead_s > 0:
                        self._lag_s = 0.0
                        time.sleep(min(ahead_s, PACING_SLEEP_MAX_S))
                        continue
                    self._lag_s = -ahead_s
                    if self._lag_s > max_lag_s:
                        # Even without renders physics cannot keep up: let the sim clock slip instead of stamping
                        # samples ever later than they are received.
                        anchor_wall, anchor_sim = time.perf_counter(), self._sim_ns
                        self.start_ns = now_ns() - self._sim_ns
                        self._clock_slips += 1
                        self._slipped_s += self._lag_s
                        self._lag_s = 0.0
                with self._lock:
                    self._step_and_publish()
                self._rtf_wall_s, self._rtf_sim_ns = (wall0, time.perf_counter()), (sim0, self._sim_ns)
        except BaseException as exc:  # surface it to readers instead of dying silently
            self._thread_error = exc
            ready.set()
            for device in self._devices:
                device._buffer.close(f"the sim rig's physics thread failed: {exc!r}")
        finally:
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None

    def real_time_factor(self) -> float:
        """Simulated seconds per wall second over the last run (threaded: since start(); lockstep: last advance())."""
        wall = self._rtf_wall_s[1] - self._rtf_wall_s[0]
        sim = (self._rtf_sim_ns[1] - self._rtf_sim_ns[0]) / NS_PER_S
        return sim / wall if wall > 0 else 0.0

    def stats(self) -> dict:
        return {
            "mode": self._mode,
            "sim_time_s": self._sim_ns / NS_PER_S,
            "real_time_factor": self.real_time_factor(),
            "frames_rendered": self._render_count,
            "mean_render_ms": 1e3 * self._render_seconds / self._render_count if self._render_count else 0.0,
            "renders_shed": self._renders_shed,
            "clock_slips": self._clock_slips,
            "slipped_s": self._slipped_s,
            "dropped": {d.name: d.dropped for d in self._devices},
            "published": {d.name: d.published for d in self._devices},
        }

    @property
    def thread_error(self) -> BaseException | None:
        return self._thread_error

    def close(self) -> None:
        """Stop physics; every further read raises DeviceDisconnected. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=THREAD_JOIN_TIMEOUT_S)
        for device in self._devices:
            device._buffer.close()
        if self._renderer is not None:
            try:
                self._renderer.close()
            except RuntimeError:
                pass  # owned by another thread that is gone; the context dies with the process
            self._renderer = None

    @property
    def closed(self) -> bool:
        return self._closed

    def _device_started(self) -> None:
        if self._mode != "lockstep":
            self.start()

    def _device_closed(self) -> None:
        if all(device._buffer.closed for device in self._devices):
            self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- queries (tests, rollouts) -------------------------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """(7,) measured TCP (hand flange) pose x, y, z, qw, qx, qy, qz in the base frame."""
        b = self.index.tcp_body
        with self._lock:  # a consistent pose while the physics thread steps
            return np.concatenate([self.data.xpos[b], self.data.xquat[b]])

    def object_pose(self, name: str) -> np.ndarray:
        if name not in self.index.object_bodies:
            raise KeyError(f"no object {name!r}; objects: {sorted(self.index.object_bodies)}")
        b = self.index.object_bodies[name]
        with self._lock:
            return np.concatenate([self.data.xpos[b], self.data.xquat[b]])

    def hinge_angle(self, box_name: str) -> float:
        """Opening angle (rad) of a hinged box's lid: 0 closed."""
        if box_name not in self.index.hinge_qpos:
            raise KeyError(f"no hinged box {box_name!r}; hinged boxes: {sorted(self.index.hinge_qpos)}")
        with self._lock:
            return float(self.data.qpos[self.index.hinge_qpos[box_name]])

    def hand_touches(self, name: str) -> bool:
        """Whether any hand geom is in contact with object (or hinged box) `name` now."""
        if name not in self.index.object_geoms:
            raise KeyError(f"no object {name!r}; objects: {sorted(self.index.object_geoms)}")
        with self._lock:
            d = self.data
            ncon = d.ncon
            if ncon == 0:
                return False
            g1, g2 = d.contact.geom1[:ncon], d.contact.geom2[:ncon]
            on_object = np.isin(g1, self.index.object_geoms[name]) | np.isin(g2, self.index.object_geoms[name])
            return bool(np.any(on_object & (self._hand_geom[g1] | self._hand_geom[g2])))

    def contact_force_on_pad(self, pad_name: str) -> np.ndarray:
        """(3,) world-frame total contact force on one pad, from the current contacts."""
        if pad_name not in PAD_NAMES:
            raise KeyError(f"no pad {pad_name!r}; pads: {PAD_NAMES}")
        with self._lock:
            return self._pads.total_force_world(self.data)[PAD_NAMES.index(pad_name)]

    def pad_touch_force(self) -> np.ndarray:
        """(8,) MuJoCo touch-sensor readings (normal force within each pad's volume): an independent check."""
        with self._lock:
            return self.data.sensordata[self.model.sensor_adr[self.index.pad_touch_sensors]].copy()

    def pad_frames_world(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return self._pads.pad_frames_world(self.data)

    def measure_taxels(self) -> np.ndarray:
        """(8, 15, 3) taxel forces from the current contacts (what the next tactile sample would carry)."""
        with self._lock:
            return self._pads.measure(self.data)

    def external_wrench(self) -> np.ndarray:
        """(6,) force and torque (about the TCP) that contacts apply to the hand, in the base frame."""
        d = self.data
        wrench = np.zeros(6)
        ncon = d.ncon
        if ncon == 0:
            return wrench
        g1, g2 = d.contact.geom1[:ncon], d.contact.geom2[:ncon]
        on1, on2 = self._hand_geom[g1], self._hand_geom[g2]
        tcp = d.xpos[self.index.tcp_body]
        for i in np.flatnonzero((on1 ^ on2) & (d.contact.efc_address[:ncon] >= 0)):
            mujoco.mj_contactForce(self.model, d, int(i), self._f6)
            force = d.contact.frame[i].reshape(3, 3).T @ self._f6[:3]  # on geom2
            if on1[i]:
                force = -force
            wrench[:3] += force
            wrench[3:] += np.cross(d.contact.pos[i] - tcp, force)
        return wrench

    # -- calibration ---------------------------------------------------------------------------------------------------
    def _intrinsics(self) -> CameraIntrinsics:
        cfg = self.config
        fovy = math.radians(float(self.model.cam_fovy[self.index.camera]))
        focal = (cfg.image_height / 2.0) / math.tan(fovy / 2.0)  # square pixels
        # pixel centres at integer coordinates (OpenCV): the optical axis crosses the image centre
        return CameraIntrinsics(width=cfg.image_width, height=cfg.image_height, fx=focal, fy=focal,
                                cx=(cfg.image_width - 1) / 2.0, cy=(cfg.image_height - 1) / 2.0)

    def _base_from_camera(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.data.cam_xmat[self.index.camera].reshape(3, 3) @ GL_TO_CV
        T[:3, 3] = self.data.cam_xpos[self.index.camera]
        return T

    def hand_base_pose_matrix(self) -> np.ndarray:
        """(4, 4) pose of the LEAP `base` link in the world."""
        b = self.model.body(HAND_PREFIX + self.hand_model.base_link).id
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T
