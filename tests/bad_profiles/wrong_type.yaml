name: Wrong type
inherits: generic_marlin
nozzle_diameter_mm: wide
