name: Template eval
inherits: generic_marlin
gcode:
  start: |
    M104 S{__import__('os').system('rm -rf /')}
