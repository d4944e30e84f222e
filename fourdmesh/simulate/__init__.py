"""Predict what a pattern becomes in hot water, and load-test the result (``fourdmesh simulate``).

* :mod:`.rods` -- the corotational rod element (energy, gradient, exact Hessian).
* :mod:`.model` -- a pattern as a rod network (beams, joints, actuators).
* :mod:`.morph` -- static equilibrium under the ramped actuation (Newton, branch choice).
* :mod:`.fit` -- best rigid fit onto the target and the deviation.
* :mod:`.frame` -- the linear space-frame load test.
* :mod:`.output` -- simulation.json, predicted.obj, predicted.png.
"""
