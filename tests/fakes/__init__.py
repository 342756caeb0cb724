"""Fake devices for driver tests (and the recorder's end-to-end tests): they speak the real wire protocols.

- `pty_link.PtyLink`: a pseudo-terminal pair whose slave path a driver opens like a USB serial port.
- `paxini_board.FakePaxiniGen1Board`: streams first-generation PaXini frames, with garbage, truncation, unplug.
- `paxini_board.FakePaxiniGen3Board`: answers paxini-sdk's High-Speed board protocol and auto-pushes frames.
- `dynamixel_bus.FakeDynamixelBus`: a Protocol 2.0 bus of LEAP servos (register files, CRC, stuffing, faults).
- `flexivrdk_fake`: a behavioural stand-in for the flexivrdk 1.x Python module (install as sys.modules['flexivrdk']).
- `realsense_recording.record_synthetic_rgbd`: writes a RealSense recording from synthetic frames with
  pyrealsense2's own software_device and recorder.
"""
