name: Unknown key
inherits: generic_marlin
process:
  layer_hieght_mm: 0.2
