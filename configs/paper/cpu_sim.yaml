# benchmarks/paper_tables.py --mode cpu: the sim rig of the demonstrations and of the evaluations (the same camera
# for both: a policy sees at evaluation what it was trained on). A small camera at 10 Hz keeps 2-core recording and
# rollouts cheap; the policy samples at 5 Hz. The L515 depth noise is on (the paper tasks' default).
sim:
  image_width: 160
  image_height: 120
  camera_hz: 10.0
