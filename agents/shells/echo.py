"""The echo agent: republishes each levels sample's h1 as an event (example)."""
import msgspec

from agents.bus.agent import Agent
from agents.bus.registry import AgentKind
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Levels


class EchoConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The agent's table in the deploy file (rigs.agents.<name>)."""
    kind: str = "echo"          # every config has `kind`
    every: int = 10             # your own fields, with units in the names
    host: str = ""              # informative (lab layouts)


class EchoParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    every: int = 10             # run-time parameters (twotank param get/set)


def body(agent: Agent) -> None:
    agent.serve_params(EchoParams(every=agent.config.every))   # twotank/<rig>/params/<name>

    def on_levels(lv: Levels) -> None:      # decoded; bad bytes -> an "echo.bad_message" event
        p = agent.take_params(lv.seq, lv.t) or agent.params.current   # applies a queued set, emits param.set
        if lv.seq % p.every == 0:
            agent.event("echo.h1", f"h1 = {lv.h1:.3f} cm", seq=lv.seq, t=lv.t, data={"h1_cm": lv.h1})

    agent.on(Stream.LEVELS, on_levels)      # subscribe; the callback only hands the bytes off
    agent.ready()                           # liveliness token LAST: subscribers exist when seen
    agent.serve()                           # each sample to its handler, until SIGINT/SIGTERM


AGENT = AgentKind("echo", EchoConfig, body)   # + its entry point: echo = "agents.shells.echo"
