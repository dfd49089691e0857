"""fishflow: controllable, photo-realistic fish animation from a video of a real fish (Lee & Chen 2003)."""
__version__ = "0.1.0"
