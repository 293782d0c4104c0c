"""The recorder: bus → Rerun mapping (pure, :mod:`.mapping`), the lossless MCAP archive
(:mod:`.archive`), the Rerun writer (:mod:`.rrd`: batched ``send_columns`` per entity, blueprint,
file and gRPC sinks), recovery of a file cut short (:mod:`.recover`) and the agent
(:mod:`.agent`, ``twotank agent recorder``). The verbs that read what it wrote are in
:mod:`agents.apps.results`."""
