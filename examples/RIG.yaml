# The real rig: RealSense cameras, PaXini tactile pads, the LEAP hand on Dynamixel, the Flexiv Rizon 4 arm.
# Every field is shown with its default (adaptac_collect/devices/real_config.py documents the same fields).
# Find serial numbers and ports with `adaptac-collect devices`. Omit a section (tactile / hand / arm) for a rig
# without that device; `cameras` may be an empty list.

name: lab-rig-1                    # recorded as the episode's rig name

cameras:                           # one entry per RealSense camera; names and serials must be distinct
  - name: front                    # topics are /camera/<name>/...
    serial: "123622270136"         # device serial (quote it: it is a string); "" = the only connected camera
    width: 640                     # colour (and aligned depth) width, pixels
    height: 480                    # colour (and aligned depth) height, pixels
    fps: 30                        # frames per second of both streams
    enable_depth: true             # stream depth aligned to the colour image
    depth_units_m: 0.001           # metres per depth unit requested from the camera (1 mm keeps depth in mm)
    playback_file: ""              # replay a recorded .db3/.bag instead of a live camera
    playback_real_time: true       # replay at the recorded rate (false: as fast as frames are read)
    frame_timeout_s: 1.0           # no frame for this long counts as a stall and triggers a reconnect
    reconnect_attempts: 3          # restarts tried after a stall/unplug before read() raises DeviceDisconnected
    reconnect_interval_s: 1.0      # pause between reconnect attempts
    queue_size: 4                  # frames buffered for read(); the oldest is dropped (and counted) when full
    base_from_camera: [1, 0, 0, 0,  0, 1, 0, 0,  0, 0, 1, 0,  0, 0, 0, 1]  # 4x4 camera pose in the robot base, row-major
  - name: wrist
    serial: "123622270555"
    width: 640
    height: 480
    fps: 30

tactile:
  backend: paxini_gen1             # paxini_gen1 (3x5 pads over serial) or paxini_gen3 (paxini-sdk)
  gen1:                            # used when backend is paxini_gen1
    ports:                         # one entry per PaXini board; each streams the tip and pulp pads of two fingers
      - path: /dev/ttyACM0         # serial device of the board
        finger_group_ee: thumb     # finger whose pads report with group byte 0xEE on this port
        finger_group_ff: index     # finger whose pads report with group byte 0xFF on this port
      - path: /dev/ttyACM1
        finger_group_ee: middle
        finger_group_ff: ring
    baudrate: 460800               # the boards' fixed rate
    idle_gap_s: 0.003              # a read this long with no bytes ends a burst (the last complete frame is accepted)
    stale_after_s: 0.1             # a pad whose newest reading is older than this is marked invalid
    queue_size: 256                # TactileFrames buffered for read(); the oldest is dropped (and counted) when full
    zero_offset_file: ""           # .npz from `adaptac-collect tactile-zero`, subtracted from every reading
  gen3:                            # used when backend is paxini_gen3
    port: /dev/ttyUSB1             # serial device of the High-Speed Communication Board
    baudrate: 921600               # the board's default rate
    pad_modules:                   # pad -> GEN3 module name; pads left out stay invalid
      thumb_tip: Thumb-Tip
      thumb_pulp: Thumb-Middle
      index_tip: Index-Tip
      index_pulp: Index-Middle
      middle_tip: Middle-Tip
      middle_pulp: Middle-Middle
      ring_tip: Ring-Tip
      ring_pulp: Ring-Middle
    along_finger_axis: y           # sensor coordinate axis (x or y) that runs along the finger towards the tip
    calibrate_on_start: false      # let the board zero its own baseline at start (the hand must be unloaded)
    stale_after_s: 0.1             # as for gen1
    queue_size: 256                # as for gen1
    zero_offset_file: ""           # as for gen1

hand:
  port: /dev/ttyUSB0               # serial device of the U2D2
  baudrate: 4000000                # bus rate set in the servos
  side: right                      # right or left: which hand model gives the joint limits
  motor_ids: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]  # Dynamixel id for joint "0".."15"
  kp: 600                          # position P gain (register 84)
  ki: 0                            # position I gain (register 82)
  kd: 200                          # position D gain (register 80)
  side_joint_kp_scale: 0.75        # MCP side joints use kp * this
  side_joints: [0, 4, 8]           # the joints that use the scaled P gain
  current_limit: 350               # register 102 in servo units (mA on the XC330): 350 LEAP Lite, 550 Full
  comm_retries: 3                  # a corrupt or missing reply is retried this many times
  max_joint_velocity_rad_s: 8.0    # command rate limit (the URDF velocity limit is 8.48 rad/s)

arm:
  robot_sn: Rizon4-123456          # robot serial number, no spaces
  network_interfaces: []           # restrict RDK discovery to these host interfaces; [] = all
  home_on_start: true              # run the home plan after enabling
  home_plan: PLAN-Home             # plan executed to home the arm
  zero_ft_sensor_on_start: true    # run ZeroFTSensor at start (nothing may touch the arm)
  operational_timeout_s: 30.0      # how long Enable() may take
  motion_timeout_s: 120.0          # how long homing / sensor zeroing may take
  command_rate_hz: 20.0            # TCP targets are streamed at this rate (5..30 Hz)
  state_rate_hz: 100.0             # read_state() delivers arm states at this rate (the RDK caches only the newest)
  max_linear_vel: 0.2              # m/s, robot-side limit passed with every command
  max_angular_vel: 1.0             # rad/s, robot-side limit
  max_linear_acc: 0.2              # m/s^2, robot-side limit
  max_angular_acc: 0.2             # rad/s^2, robot-side limit
  workspace_lower_m: [0.2, -0.6, 0.02]  # TCP box (base frame, m); targets are clamped into it
  workspace_upper_m: [0.9, 0.6, 0.8]

safety:
  command_timeout_s: 0.5           # no command for this long: the hand holds its position, the arm stops
  arm_max_linear_speed_m_s: 0.25   # host-side rate limit on streamed TCP positions
  arm_max_angular_speed_rad_s: 1.0 # host-side rate limit on streamed TCP orientations
  max_step_dt_s: 0.2               # after a pause a command moves at most this much time's worth of speed
