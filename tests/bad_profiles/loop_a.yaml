name: Loop A
inherits: loop_b
