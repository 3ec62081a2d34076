"""The readers of ``liveris import``, one module a format, each giving messages on its
source's own clock (``liveris.analysis.importer`` puts them on one):

- ``dataflash_states``: an ArduPilot DataFlash log -> uav/state;
- ``mocap``: motion capture CSV (Vicon Tracker's export, or generic) -> mcs/pose;
- ``vna``: S21 as CSV or Touchstone ``.s2p`` sweeps -> vna/s21;
- ``ris_log``: the RIS controller's applied patterns -> ris/latched and ris/applied;
- ``rows``: what the CSV readers share (rows with their line numbers, times).
"""

from __future__ import annotations

from liveris.errors import LiverisError


class SourceFormatError(LiverisError, ValueError):
    """A source file that cannot be read as its format says; one line, names the file."""
