name: Broken
build_volume: {x_mm: 220, y_mm: 220
nozzle_diameter_mm: 0.4
