"""L2 control: the wavefront sensor, the closed loop, the constrained fit, calibration planning, run and report."""
