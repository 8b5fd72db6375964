"""Vessel trees: data types, the procedural aortic-arch phantom, lumen geometry, planned routes."""
