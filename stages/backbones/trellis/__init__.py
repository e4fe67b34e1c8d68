"""TRELLIS' sparse-structure stage behind the backbone interface (``backbone=trellis``)."""
