"""Training of the U-Net first guess (Rodimkov et al. sec. 3.2): settings, circular buffer, trainer."""
