"""Kernels: the pure functions of the lab — the plant model, sensors and pump safety
(:mod:`.plant`), the control laws (:mod:`.laws`), the reference profile and disturbances
(:mod:`.reference`), the metrics (:mod:`.metrics`, :mod:`.marks`, :mod:`.batchmetrics`) and the
identification model (:mod:`.identify`). numpy, msgspec and the wire contract only: no Zenoh,
Rerun, serial or MCAP (the import-linter contracts of ``pyproject.toml``)."""
