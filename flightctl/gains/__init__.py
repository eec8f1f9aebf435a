"""Gains files: load, validate and write the TOML files in ``gains/``.

A gains file holds the fitted velocity model (the paper's Table 1) and the tunables of every
controller (Table 2). Loading checks every field (presence, type, sign, range) and the
stability of the reference model, and refuses a bad file with a one-line :class:`GainsError`
that names the file and the field, e.g.::

    gains/x.toml: [model] t_att_s must be > 0 (got -0.27)

The package: :mod:`~flightctl.gains.params` (the dataclasses), :mod:`~flightctl.gains.schema` (the
field rules and checks), :mod:`~flightctl.gains.files` (reading, resolving and writing files).
"""

from flightctl.gains.files import builtin_gains_dir, builtin_gains_names, dump_gains, load_gains, resolve_gains
from flightctl.gains.params import (VERTICAL_CONTROLLERS, EnvelopeParams, Gains, GainsError, IsmcParams,
                                    KalmanParams, LqrIsmcParams, ModelParams, PidParams, ReferenceModelParams,
                                    VerticalParams)
from flightctl.gains.schema import gains_from_dict, gains_to_dict

__all__ = ["VERTICAL_CONTROLLERS", "EnvelopeParams", "Gains", "GainsError", "IsmcParams", "KalmanParams",
           "LqrIsmcParams", "ModelParams", "PidParams", "ReferenceModelParams", "VerticalParams",
           "builtin_gains_dir", "builtin_gains_names", "dump_gains", "gains_from_dict", "gains_to_dict", "load_gains",
           "resolve_gains"]
