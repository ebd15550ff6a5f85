"""camnet's calibration pipeline: images + gravity -> camera yaws in one frame."""

__version__ = "0.1.0"
