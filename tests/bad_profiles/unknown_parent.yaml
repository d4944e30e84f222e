name: Orphan
inherits: no_such_printer
