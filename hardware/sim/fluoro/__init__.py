"""The simulated bi-planar fluoroscope: cone-beam projection, contrast, background anatomy, renderer."""
