"""The daemon (`aoctl serve`): devices, loop and calibration behind a ZeroMQ command and telemetry interface."""
