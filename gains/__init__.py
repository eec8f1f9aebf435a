"""The gains files shipped with flightctl, installed as the package ``flightctl.builtin_gains``.

``--gains hexa960`` (a name) finds ``hexa960.toml`` here from any directory; a path is read as
given (``flightctl.gains.resolve_gains``).
"""
