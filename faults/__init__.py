"""The fault scenarios shipped with flightctl, installed as the package ``flightctl.builtin_faults``
(``flightctl faults run rtk-dropout-2s``, ``--all``; the SITL reads them with ``--faults FILE``)."""
