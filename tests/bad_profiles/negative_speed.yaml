name: Negative speed
inherits: generic_marlin
process:
  print_feed_mm_min: -5000
