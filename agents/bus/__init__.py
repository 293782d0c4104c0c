"""The bus: what every agent shares — the deploy loader (:mod:`.deploy`), the Zenoh session
(:mod:`.session`), the agent runtime (:mod:`.agent`: liveliness, params, shutdown), the registry
of agent kinds (:mod:`.registry`), the lock-step feed (:mod:`.feed`), events, the manifest, the
router and the credentials."""
