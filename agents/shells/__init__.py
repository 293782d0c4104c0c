"""The agents' shells: one small module per agent kind around its kernel — the sim plant
(:mod:`.plant`, on the plant-side shell both plant sides share, :mod:`.plantside`), the
controller, the scheduler, the metrics agent, the recorder (:mod:`.recorder`) and the echo
example. Each exports ``AGENT`` (:class:`agents.bus.registry.AgentKind`)."""
