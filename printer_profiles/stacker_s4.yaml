# Stacker S4, the printer of the 4DMesh paper: 520 x 320 x 625 mm, 0.8 mm nozzle,
# 0.2 mm layers at 5000 mm/min in PolyMax PLA.
name: Stacker S4
inherits: generic_marlin
connection:
  baud: 250000
build_volume: {x_mm: 520, y_mm: 320, z_mm: 625}
bed_margin_mm: 10
nozzle_diameter_mm: 0.8
filament_diameter_mm: 1.75
motion:
  max_feedrate_mm_s: {x: 250, y: 250, z: 10, e: 40}
  max_accel_mm_s2: {x: 2000, y: 2000, z: 100, e: 5000}
  print_accel_mm_s2: 1200
  travel_accel_mm_s2: 2000
  junction_deviation_mm: 0.05
process:
  layer_height_mm: 0.2
  line_width_mm: 0.9
  print_feed_mm_min: 5000
  first_layer_feed_mm_min: 2500
  travel_feed_mm_min: 9000
  retract_mm: 1.5
  retract_feed_mm_min: 2400
  retract_min_travel_mm: 3.0
  block_overlap_mm: 0.4
  joint_density: 0.5
  passive_end_mm: 0  # none: the actuator meets the joint, fused by block_overlap_mm (null: one line width)
temperatures:
  hotend_c: 215
  bed_c: 60
  hotend_max_c: 285
  bed_max_c: 100
park_x_mm: 0
park_y_mm: 300
