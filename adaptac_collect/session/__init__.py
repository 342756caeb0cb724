"""A recording session: the rig, the controller driving it (scripted, teleop, policy or none), the recorder, and the
runner that owns signals, pacing, progress and the summary."""
