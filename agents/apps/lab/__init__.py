"""``twotank lab``: the rig as a shared remote lab — accounts, a queue per rig, the safety gate,
a live view and the results in the browser (docs/lab-service.md).

One process, ``twotank lab serve``: a Starlette application on uvicorn (:mod:`.web`, :mod:`.pages`)
over :mod:`.service` (who may do what; a submission checked whole before it is stored), the SQLite
store (:mod:`.store`), the dispatcher that starts each experiment as a ``twotank run`` child process
(:mod:`.runner`), the live feed of a running one (:mod:`.live`), the report and CSV made on demand
(:mod:`.products`). The seams to the own-law issue, ``check_law`` and ``gate``, are :mod:`.seams`.
The web stack is the ``lab`` extra: this package imports it only in :mod:`.web` and ``serve``.
"""
