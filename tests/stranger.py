"""A stranger on the lab's router: a plain zenoh-python client (no credentials, nothing of the lab's
runtime) that fuzzes, spoofs and floods a running rig's keys, as the outside checks of issue 31
did. Used by tests/test_fuzz_lab.py and bench/bench_fuzz_lab.py (the long version).

Everything it puts goes through a publisher of its own with ``CongestionControl.BLOCK`` (every
put leaves its session; what the router then does with it is what is tested), and it counts what
it sent per key (:attr:`Stranger.sent`).
"""

from __future__ import annotations

import random
import threading
import time

import zenoh

from fuzz import good, payloads
from labnet import client_config
from twotank_msgs import encode, keys
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Levels, Pump

#: The keys of a rig the outside checks fuzzed (a batch key among them).
FUZZED = (Stream.LEVELS, Stream.PUMP, Stream.REFERENCE, Stream.DISTURBANCE, Stream.OPERATOR)


class Stranger:
    """A plain client of the router at ``endpoint``: fuzz, spoof, flood (see the module docstring)."""

    def __init__(self, endpoint: str, rig: str):
        self.rig = rig
        self.session = zenoh.open(client_config(endpoint))
        self.sent: dict[str, int] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.stop = threading.Event()

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(payload)
        self.sent[key] = self.sent.get(key, 0) + 1

    def keys(self) -> list[str]:
        """The rig's fuzzed stream keys and its levels batch key."""
        return [keys.stream(self.rig, s) for s in FUZZED] + [keys.batch(self.rig, Stream.LEVELS)]

    def fuzz(self, n: int, seed: int = 31, k: int = 10, pace_s: float = 0.0) -> None:
        """``n`` hostile payloads (tests/fuzz.py) on each fuzzed key, interleaved; ``pace_s`` between
        rounds (0: flat out)."""
        gens = {key: payloads(key.rsplit("/", 1)[1], n, seed, k) for key in self.keys()}
        for _ in range(n):
            if self.stop.is_set():
                return
            for key, gen in gens.items():
                self.put(key, next(gen))
            if pace_s:
                time.sleep(pace_s)

    def spoof(self, seq: int, t: float, h1: float = 99.0, u: float = 12.0) -> None:
        """A Levels of sample ``seq`` at ``t`` (h1 cm, u_applied V chosen to be told apart), and a
        pump command for it in the controller's name."""
        self.put(keys.stream(self.rig, Stream.LEVELS), encode(Levels(t=t, seq=seq, h1=h1, h2=1.0, u_applied=u)))
        self.put(keys.stream(self.rig, Stream.PUMP), encode(Pump(t=t, seq=seq, u=u, source="controller")))

    def new_rigs(self, n: int, seed: int = 20) -> None:
        """A valid Levels on ``n`` rigs nobody runs (new names each)."""
        rng = random.Random(seed)
        for i in range(n):
            self.put(keys.stream(f"r{i}x{rng.randrange(10**9)}", Stream.LEVELS), encode(good(Stream.LEVELS)))

    def flood(self, key: str, payload: bytes, seconds: float) -> int:
        """``payload`` on ``key`` flat out for ``seconds``; how many went."""
        t_end, sent = time.monotonic() + seconds, 0
        while time.monotonic() < t_end and not self.stop.is_set():
            self.put(key, payload)
            sent += 1
        return sent

    def close(self) -> None:
        self.stop.set()
        for p in self._pubs.values():
            p.undeclare()
        self.session.close()
