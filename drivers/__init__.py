"""Device interfaces and hardware drivers (the device-layer issue builds them)."""
