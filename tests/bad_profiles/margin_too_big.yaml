name: No room
inherits: generic_marlin
bed_margin_mm: 200
