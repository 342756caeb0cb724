# The generalisation table (paper Table IV: 5 unseen objects x 4 random poses per task): objects that differ from
# the training object in shape, size, mass, friction and colour, given as task.object (reorient, flip) or task.box
# (open_box) of `adaptac-collect eval --config`. Positions are placeholders: the task places the object from the
# seed. Sizes are MuJoCo half-sizes (m).
open_box:
  - {box: {name: box, base_size: [0.05, 0.07, 0.035], lid_mass: 0.06, rgba: [0.2, 0.3, 0.6, 1], lid_rgba: [0.3, 0.45, 0.8, 1]}}
  - {box: {name: box, base_size: [0.07, 0.09, 0.045], lid_mass: 0.12, rgba: [0.15, 0.15, 0.15, 1], lid_rgba: [0.25, 0.25, 0.25, 1]}}
  - {box: {name: box, base_size: [0.06, 0.06, 0.03], lid_thickness: 0.004, lid_mass: 0.05, rgba: [0.8, 0.8, 0.8, 1], lid_rgba: [0.95, 0.95, 0.95, 1]}}
  - {box: {name: box, base_size: [0.065, 0.1, 0.04], lid_mass: 0.1, friction: 0.7, rgba: [0.6, 0.15, 0.15, 1], lid_rgba: [0.8, 0.2, 0.2, 1]}}
  - {box: {name: box, base_size: [0.055, 0.075, 0.05], tab_size: [0.006, 0.02, 0.016], lid_mass: 0.07, rgba: [0.2, 0.5, 0.25, 1], lid_rgba: [0.3, 0.7, 0.35, 1]}}
reorient:
  - {object: {name: cup, shape: cylinder, size: [0.025, 0.035], position: [0.5, 0, 0], mass: 0.05, friction: 0.15, rgba: [0.95, 0.95, 0.9, 1], handle_size: [0.008, 0.004, 0.014]}}  # a small paper cup
  - {object: {name: cup, shape: cylinder, size: [0.035, 0.05], position: [0.5, 0, 0], mass: 0.2, friction: 0.15, rgba: [0.2, 0.35, 0.7, 1], handle_size: [0.012, 0.005, 0.02]}}
  - {object: {name: cup, shape: cylinder, size: [0.03, 0.04], position: [0.5, 0, 0], mass: 0.1, friction: 0.25, rgba: [0.15, 0.15, 0.15, 1], handle_size: [0.01, 0.005, 0.016]}}
  - {object: {name: cup, shape: box, size: [0.028, 0.028, 0.045], position: [0.5, 0, 0], mass: 0.12, friction: 0.15, rgba: [0.8, 0.3, 0.2, 1], handle_size: [0.01, 0.005, 0.018]}}  # a square mug
  - {object: {name: cup, shape: cylinder, size: [0.032, 0.06], position: [0.5, 0, 0], mass: 0.15, friction: 0.2, rgba: [0.3, 0.7, 0.4, 1], handle_size: [0.012, 0.005, 0.022]}}
flip:
  - {object: {name: sponge, shape: box, size: [0.06, 0.025, 0.012], position: [0.5, 0, 0], mass: 0.05, friction: 1.0, rgba: [0.2, 0.3, 0.8, 1]}}  # a whiteboard eraser
  - {object: {name: sponge, shape: box, size: [0.045, 0.03, 0.015], position: [0.5, 0, 0], mass: 0.02, friction: 1.2, rgba: [0.3, 0.75, 0.3, 1]}}
  - {object: {name: sponge, shape: box, size: [0.055, 0.04, 0.018], position: [0.5, 0, 0], mass: 0.04, friction: 1.1, rgba: [0.9, 0.45, 0.15, 1]}}
  - {object: {name: sponge, shape: box, size: [0.05, 0.035, 0.012], position: [0.5, 0, 0], mass: 0.03, friction: 0.8, rgba: [0.95, 0.95, 0.95, 1]}}
  - {object: {name: sponge, shape: box, size: [0.05, 0.032, 0.02], position: [0.5, 0, 0], mass: 0.06, friction: 1.2, rgba: [0.6, 0.2, 0.6, 1]}}
