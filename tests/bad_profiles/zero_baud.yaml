name: Zero baud
inherits: generic_marlin
connection:
  baud: 0
