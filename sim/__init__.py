"""L2 simulated bench: optics, bimorph mirror, cameras and HV controller behind the driver interfaces."""
