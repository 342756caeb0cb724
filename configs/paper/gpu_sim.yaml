# benchmarks/paper_tables.py --mode gpu: the sim rig of the demonstrations and evaluations at the L515's 640 x 480
# (the rig's default camera), 30 Hz.
sim:
  image_width: 640
  image_height: 480
  camera_hz: 30.0
