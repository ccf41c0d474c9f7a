"""panrecon_jax: zero-shot panoptic 3D reconstruction from posed RGB-D frames."""

__version__ = "0.1.0"
