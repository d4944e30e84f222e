"""Textual screens for fourdmesh: a job's progress and controls, and calibration entry.

The apps hold no printing or calibration logic of their own: the job screen renders the
:class:`~fourdmesh.printer.job.JobManager`'s events and calls its public methods; the
calibration screen checks, fits and stores values through :mod:`fourdmesh.calibration`.
Serial I/O never runs on the UI thread: the job runs in a thread worker and reaches the
screen only as posted messages.
"""
