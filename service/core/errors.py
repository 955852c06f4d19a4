"""The project's error types: one-line messages naming the problem, never a traceback for bad input."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration or parameter file is invalid; the message is one line naming the problem."""


class CodecError(ValueError):
    """Bad use of the codec or a DBC it cannot serve (one-line message)."""
