name: Bed too hot
inherits: generic_marlin
temperatures:
  bed_c: 130
