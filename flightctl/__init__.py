"""flightctl: reference-model integral sliding mode velocity control (RM-ISMC) for multirotors."""

__version__ = "0.1.0"
