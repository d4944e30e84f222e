name: Template brace
inherits: generic_marlin
gcode:
  end: |
    M104 S{hotend_c
