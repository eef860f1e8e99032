"""pica_ti: physics-integrated clothed avatars (Taichi + torch)."""

__version__ = "0.1.0"
