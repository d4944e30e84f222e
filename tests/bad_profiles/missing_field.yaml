name: No build volume
nozzle_diameter_mm: 0.4
filament_diameter_mm: 1.75
