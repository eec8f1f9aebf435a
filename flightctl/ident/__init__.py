"""Identification of the velocity model of eq. (5)-(6) from flight logs (``flightctl identify``).

- :mod:`~flightctl.ident.record`: the flight-record CSV contract (runtime writes, we read)
- :mod:`~flightctl.ident.logs`: readers (PX4 ULog via pyulog, flight records); all file I/O
- :mod:`~flightctl.ident.signals`: pure preparation (Euler angles, resampling, windows)
- :mod:`~flightctl.ident.fit`: pure fitting (attitude loop, drag and latency)
- :mod:`~flightctl.ident.identify`: per-axis identification of a flight
- :mod:`~flightctl.ident.plot`, :mod:`~flightctl.ident.command`: figure and CLI
"""
