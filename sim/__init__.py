"""Simulated bench behind the driver interfaces (the device-layer issue builds it)."""
