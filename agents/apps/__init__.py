"""The applications: the command line (:mod:`.cli`) and its verbs — the launcher, sweep and tune,
identify, report/export/replay/view (:mod:`.results`), monitor, operator, calibrate, emulate."""
