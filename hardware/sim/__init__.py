"""Simulated X-ray suite: aortic-arch phantom, MuJoCo guidewire, bi-planar fluoroscopy, scripted expert."""
