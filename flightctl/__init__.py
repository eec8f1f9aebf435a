"""flightctl: reference-model integral sliding mode velocity control (RM-ISMC) for multirotors."""

# The one version source: pyproject.toml reads it from here ([tool.setuptools.dynamic], without
# importing the package), so a checkout, an editable install and the wheel all say the same.
__version__ = "0.1.0"
