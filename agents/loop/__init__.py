"""The closed loop: one step (:mod:`.step`), what it is fed at each sample (:mod:`.inputs`), the
scenario that describes a run (:mod:`.scenario`), a run in one process (:mod:`.simulate`) and the
one batch engine for many variants (:mod:`.batch`), all giving :class:`agents.core.result.Result`.
Kernels and the core only: no I/O but reading the run's own files."""
