"""fluxtrack service: estimators, CAN and zenoh I/O, and the `fluxtrack` command line."""

__version__ = "0.1.0"
