"""The target surface: mesh files and CAD in, the open-disk check, decimation, built-in samples."""
