"""The agents' shells: one small module per agent kind around its kernel — the plant side
(:mod:`.plant`), the controller, the scheduler, the metrics agent, the recorder (:mod:`.recorder`)
and the echo example. Each exports ``AGENT`` (:class:`agents.bus.registry.AgentKind`)."""
