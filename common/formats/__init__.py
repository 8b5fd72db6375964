"""File formats shared by the simulator, the console and training: CVAT annotations, demonstrations."""
