"""bev360: bird's-eye-view mapping from a single 360° dual-fisheye camera."""

__version__ = "0.1.0"
