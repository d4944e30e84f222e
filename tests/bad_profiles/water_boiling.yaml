name: Boiling
inherits: generic_marlin
trigger:
  water_temp_c: 120
