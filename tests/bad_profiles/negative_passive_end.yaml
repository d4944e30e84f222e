name: Negative passive ends
inherits: generic_marlin
process:
  passive_end_mm: -1
