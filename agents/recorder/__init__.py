"""The recorder: bus → Rerun mapping (pure kernel), MCAP archive, Rerun writer, and the verbs that use them.

- :mod:`.mapping`  pure: bus key + decoded message → Rerun rows (entity, times, value), series styling
  and units, the blueprint as plain data.
- :mod:`.archive`  the lossless MCAP archive of the raw bus (key, msgpack bytes, sample and receive time).
- :mod:`.rrd`      the Rerun writer: batched ``send_columns`` per entity, blueprint, file and gRPC sinks.
- :mod:`.agent`    ``twotank agent recorder``; :mod:`.replay`, :mod:`.export`, :mod:`.report`: the verbs.
"""
