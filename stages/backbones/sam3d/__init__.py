"""SAM 3D Objects' geometry stage behind the backbone interface (``backbone=sam3d``)."""
