"""``twotank run DEPLOY.toml [--out DIR] [--set KEY=VALUE]...``: a whole lab on this host.

1. Loads and checks the deploy file (every agent table, every scenario): a bad field is an error
   naming it, before anything starts (exit 2) — :mod:`.command`.
2. Plans the endpoints (:mod:`.topology`): a router (``twotank router``, a Python process in router
   mode) on 127.0.0.1 on a free port, unless the deploy file says otherwise (``[router]``); or, in
   ``zenoh.mode = "peer"``, no router: each agent gets a listen port and the endpoints of all the
   others. The router is started and waited for until it says it listens, so every session below
   connects at its first attempt (:mod:`.supervisor`, :mod:`.procs`).
3. Opens its own session, subscribes to every rig's streams (the trace, :mod:`.collector`),
   declares the token ``twotank/<rig>/alive/launcher`` of each rig (the plants wait for it: nothing
   is missed), and starts every agent as its own OS process: ``python -m agents.apps.cli agent KIND
   --config DEPLOY --rig RIG --name NAME --connect ENDPOINT [--set ...]`` (its log in ``DIR/logs/``).
   Via a router, the recorders are started already while the router starts: they are the slowest
   to come up (Rerun's import), and they publish nothing the trace needs before the plants start.
4. Waits until every agent's liveliness token is up, runs to the end (every plant has published
   its last sample, every metrics agent its final metrics) with a progress bar on stderr (sim
   time, × real time, ETA; plain lines when stderr is not a tty, :mod:`.progress`).
5. Stops everything (SIGTERM, wait, SIGKILL as a last resort, by pid): the agents, then the
   recorders — waited for as long as they need to finish their files (they report it with the event
   ``recorder.finished``; the launcher checks the footers itself and says loudly if a file is
   incomplete, with the ``twotank export`` line that rebuilds it) — then the router. Writes
   ``DIR/summary.json`` (:mod:`agents.core.summary`, the file ``twotank simulate`` writes),
   ``DIR/<rig>.npz`` (the trace, :mod:`agents.core.result`) and ``DIR/events.jsonl`` (:mod:`.outputs`);
   exits 0.

The run's manifest (:mod:`agents.bus.manifest`: project version and git commit, the deploy,
scenario, gains, model and rig files with their hashes and text, rigs, firmware, calibration, the
laws' gains, hosts, start time, ``--operator`` and ``--note``) is written to ``DIR/manifest.json``
before any agent starts, handed to the recorders (``--manifest``: Rerun recording properties, MCAP
metadata) and put in summary.json (``manifest``, with the firmware each board's hello reported).
The launcher's trace includes the rig's ``operator`` stream: when the person at the rig marked a
disturbance (``twotank operator``), the summary's metrics are computed again from the trace with
the marked window (:mod:`agents.kernels.marks`, on the metrics kernel), and each disturbance
says which times it used (``time_source`` "marked" / "scheduled", ``scheduled_t_start_s``...;
the run's ``disturbance_times``).

Every end writes them — a normal end, Ctrl-C, an agent lost, a stall — with a ``status``
("completed", "interrupted", "aborted: controller lost at t = 12.3 s", "aborted: stalled at t = …")
and what was captured (samples per rig, whether the recording is complete). The trace's ``u`` is what
the plant applied (``u_applied``), its ``u_cmd`` the rig's controller's commands; commands from any
other source are counted in the summary, never stored as the law's output. The trace is kept as raw
bytes up to a bound (:mod:`.collector`); beyond, samples are dropped and counted. ``--out`` is
resolved against the caller's working directory (the agents run from the install root).

An agent that dies or never comes up: a message naming it, everything else stopped, exit 1 —
unless its deploy table says ``restart = "on-failure"`` (:mod:`.supervisor`). The plant side
meanwhile does what the safety rules say (a controller's loss: pump 0) and publishes ``agent.lost``
/ ``agent.up``.
"""

from agents.apps.launcher.command import cli
from agents.apps.launcher.lab import run
from agents.apps.launcher.topology import LAUNCHER, ROOT, free_port

__all__ = ["LAUNCHER", "ROOT", "cli", "free_port", "run"]
