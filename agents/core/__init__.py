"""The core layer: what every other layer may use — typed config loading (:mod:`.config`), the pump
limits (:mod:`.limits`), pairing messages by seq (:mod:`.pairing`), the one result type of a run
(:mod:`.result`); the numeric helpers of the
core layer stay at :mod:`agents.core.numeric`. It imports nothing of ``agents`` above it, and only
msgspec, numpy and ``twotank_msgs`` from outside."""
