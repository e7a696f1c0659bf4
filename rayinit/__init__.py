"""rayinit: sparse-view camera initialisation by SfM with a learned ray-diffusion fallback."""

__version__ = "0.1.0"
