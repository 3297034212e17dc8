"""Training of the U-Net first guess (paper 3.2): settings, circular buffer, trainer."""
