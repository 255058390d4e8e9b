"""Dask's own shutdown noise, told apart from errors in a script's stderr."""

import re

# A worker whose heartbeat is in flight when the cluster shuts down logs this
# ERROR and its traceback, ending in the CommClosedError, after the work is done
# and whatever the caller does (dask/distributed's noisy shutdown: e.g.
# NVIDIA-NeMo/Curator#9, dask/distributed#9032).
_HEARTBEAT_AT_SHUTDOWN = re.compile(
    r"[^\n]*distributed\.worker - ERROR - Failed to communicate with scheduler during heartbeat\."
    r".*?\n[ \t]*distributed\.comm\.core\.CommClosedError: [^\n]*Stream is closed\n?",
    re.S,
)


def without_shutdown_noise(stderr: str) -> str:
    """`stderr` without the heartbeat-at-shutdown blocks (everything else kept)."""
    return _HEARTBEAT_AT_SHUTDOWN.sub("", stderr)
