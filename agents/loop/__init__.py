"""The closed loop: one step (:mod:`.step`), the scenario that describes a run (:mod:`.scenario`),
a run in one process (:mod:`.simulate`) and batches of variants (:mod:`.batch`). Kernels and the
core only: no I/O but reading the run's own files."""
