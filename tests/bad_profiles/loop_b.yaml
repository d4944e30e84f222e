name: Loop B
inherits: loop_a
