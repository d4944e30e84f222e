name: Klipper
inherits: generic_marlin
firmware: klipper
