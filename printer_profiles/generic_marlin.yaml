# A generic Marlin 2 printer: a starting point for your own profile.
# Copy this file to ~/.config/fourdmesh/profiles/my_printer.yaml, set `inherits: generic_marlin`
# and keep only the fields you change.
name: Generic Marlin 2
firmware: marlin
connection:
  baud: 115200
  rx_buffer_bytes: 128        # Marlin RX_BUFFER_SIZE on most boards
  command_buffer: 4           # Marlin BUFSIZE
  connect_timeout_s: 10
  ok_timeout_s: 5
  busy_timeout_s: 300
  reset_on_open: true
  max_line_chars: 95          # Marlin MAX_CMD_SIZE - 1: longer lines are refused before sending
build_volume: {x_mm: 220, y_mm: 220, z_mm: 250}
bed_margin_mm: 5
nozzle_diameter_mm: 0.4
filament_diameter_mm: 1.75
motion:
  max_feedrate_mm_s: {x: 300, y: 300, z: 5, e: 25}
  max_accel_mm_s2: {x: 3000, y: 3000, z: 100, e: 10000}
  print_accel_mm_s2: 1000
  travel_accel_mm_s2: 1500
  junction_deviation_mm: 0.013
  min_segment_time_us: 20000
  planner_moves: 16
process:
  layer_height_mm: 0.2
  line_width_mm: 0.45
  print_feed_mm_min: 2400
  first_layer_feed_mm_min: 1200
  travel_feed_mm_min: 9000
  z_feed_mm_min: 600
  retract_mm: 1.0
  retract_feed_mm_min: 2400
  retract_min_travel_mm: 2.0
  z_hop_mm: 0.0
  block_overlap_mm: 0.2
  joint_density: 0.5
  passive_end_mm: null  # passive block at each beam end; null: one line width, 0: none
  extrusion_multiplier: 1.0
  fan_percent: 100
# E, nu and strength drive `fourdmesh simulate` (the paper's PLA: 3.5 GPa, 0.36; 50 MPa tensile).
material: {name: PLA, density_g_cm3: 1.24, glass_transition_c: 65,
           youngs_modulus_mpa: 3500, poisson_ratio: 0.36, tensile_strength_mpa: 50}
temperatures:
  hotend_c: 210
  bed_c: 60
  standby_c: null
  hotend_max_c: 275
  bed_max_c: 110
park_x_mm: 0
park_y_mm: 0
pause_z_lift_mm: 10
gcode:
  start: |
    M140 S{bed_c}
    M104 S{hotend_c}
    G28
    M190 S{bed_c}
    M109 S{hotend_c}
    G90
    M83
    G92 E0
    M106 S{fan_pwm}
  end: |
    M104 S0
    M140 S0
    M107
    G91
    G1 E-{retract_mm} F{retract_feed_mm_min}
    G1 Z10 F600
    G90
    G1 X{park_x_mm} Y{park_y_mm} F{travel_feed_mm_min}
    M84
  pause: |
    G91
    G1 E-{retract_mm} F{retract_feed_mm_min}
    G1 Z{z_lift_mm} F600
    G90
    G1 X{park_x_mm} Y{park_y_mm} F{travel_feed_mm_min}
  resume: |
    M109 S{hotend_c}
  cancel: |
    M104 S0
    M140 S0
    M107
    G91
    G1 Z10 F600
    G90
    G1 X{park_x_mm} Y{park_y_mm} F{travel_feed_mm_min}
    M84
trigger:
  water_temp_c: 79.4          # 175 F, well above PLA's Tg (65 C / 149 F)
  time_min: 2.5
  resolidify_temp_c: 60       # 140 F: take the piece out once the water is this cool
  sugar_density_g_cm3: null   # ~1.25 (PLA's density) to cancel gravity on large pieces
