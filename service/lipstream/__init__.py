"""lipstream: streaming lip-sync from speech audio.

The DSP lives in :mod:`lipstream.core` (pure, sans-I/O); the WebSocket service in
:mod:`lipstream.server`; the command line in :mod:`lipstream.cli`.
"""

__version__ = "0.1.0"
