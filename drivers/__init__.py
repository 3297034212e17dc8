"""L1 device layer: the mirror and camera interfaces, the safety interlock, the HV controller and camera drivers."""
