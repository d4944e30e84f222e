name: Too hot
inherits: generic_marlin
temperatures:
  hotend_c: 300
  hotend_max_c: 275
