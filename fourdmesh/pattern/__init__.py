"""The flat pattern as data, its actuators and joints, how faithful it is, and its density search."""
