"""The metrics agent: streams :class:`agents.kernels.metrics.MetricsKernel` over its rig's samples,
publishes ``metrics`` every ``period_s`` of experiment time and the final figures (``final`` true)
once the plant's last sample N has been seen.

Sample k is fed as (t_k, h1_k, h2_k, r_k, u_k) for k = 0..N-1 — the in-process simulator's
order — with h1, h2 from ``levels`` k, r from ``reference`` k and u_k the voltage the plant
actually applied over [t_k, t_k+1), which ``levels`` k+1 carries (``u_applied``): the figures
are those of what the pump did, after safety, not of what was commanded. Off the critical path:
the agent only listens, and buffers by seq whatever arrives first.

It starts from the first sample it can feed: sample 0 at a normal start; a metrics agent started
(or restarted) mid-run starts from the first sample whose levels and reference it has (the
scheduler republishes its window when this agent's token appears) and says so: its Metrics carry
``from_seq`` > 0 (partial figures, over samples from_seq..), and it publishes as usual.

A realtime sample can be lost on the way (a router restarted, a cable pulled between hosts): one
still missing when a sample ``GAP_WAIT_S`` later has arrived, or when the run's last sample has, is
skipped (a ``metrics.gap`` event per gap; ``n_samples`` of the figures counts the samples in them).

Bad input is rejected and counted, never a crash: a message that does not decode, a levels that
cannot be the plant's or a reference that is no sample of this run (``metrics.bad_message``), a
sample the kernel cannot take (``metrics.bad_sample``, e.g. out of order).
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta

from agents.core.limits import not_a_plant_sample
from agents.core.pairing import SeqJoin
from agents.kernels.metrics import MetricsKernel
from agents.bus.agent import Agent
from agents.bus.registry import AgentKind
from twotank_msgs.codec import encode
from twotank_msgs.keys import Stream
from twotank_msgs.messages import Levels, Reference

#: A sample still missing when one this much later (experiment time, s) has arrived is taken as lost.
GAP_WAIT_S = 2.0


class MetricsAgentConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The metrics agent: publishes running metrics every ``period_s`` of experiment time and the
    final ones at the end of the run."""

    kind: Literal["metrics"] = "metrics"
    period_s: Annotated[float, Meta(gt=0.0)] = 10.0
    host: str = ""


class MetricsFeed:
    """The rig's samples joined by seq (levels k, levels k+1, reference k) and fed to the kernel in
    order, with the start (first complete sample), the gaps and the final figures."""

    def __init__(self, agent: Agent):
        scen = agent.scenario
        self.agent, self.ts, self.n = agent, float(scen.ts_s), scen.n_samples
        self.kern = MetricsKernel.from_scenario(scen)
        self.every = max(1, int(round(agent.config.period_s / scen.ts_s)))
        self.gap_wait = max(10, int(round(GAP_WAIT_S / scen.ts_s)))  # samples
        # below the floor (the next sample to feed, once started) a sample is dropped
        self.join = SeqJoin(("levels", "reference"), limit=None)
        self.levels, self.refs = self.join.buffers["levels"], self.join.buffers["reference"]
        self.k: int | None = None  # next sample to feed (None: not started yet)
        self.k0 = 0  # first sample fed (> 0: joined mid-run, partial figures)
        self.done = False
        self.newest = self.newest_ref = -1  # newest levels / reference seq kept (both must move past a gap)
        self.gap_from: int | None = None  # first sample of a gap being skipped
        self.pub = None
        self.bad_samples = 0  #: samples the kernel could not take (skipped, each reported)

    # -- the handlers ---------------------------------------------------------------------------
    def on_levels(self, lv: Levels) -> None:
        if not self.done and self.join.add("levels", lv.seq, lv):
            self.newest = max(self.newest, lv.seq)
            self.advance()

    def on_reference(self, r: Reference) -> None:
        if not self.done and self.join.add("reference", r.seq, r.r):
            self.newest_ref = max(self.newest_ref, r.seq)
            self.advance()

    def check_levels(self, lv: Levels) -> str | None:
        """Why ``lv`` is no sample of this rig's plant (:func:`agents.core.limits.not_a_plant_sample`:
        a seq past the run's end, a t that is not seq·Ts, a voltage outside the pump's range), or None."""
        return not_a_plant_sample(lv.seq, lv.t, lv.u_applied, self.n, self.ts)

    def check_reference(self, r: Reference) -> str | None:
        """Why ``r`` is no reference of this run's samples (a seq past its end, a t that is not
        seq·Ts), or None."""
        if r.seq > self.n or abs(r.t - r.seq * self.ts) > 0.5 * self.ts:
            return f"reference for seq {r.seq} at t = {r.t} s is no sample of this run (0..{self.n}, Ts = {self.ts} s)"
        return None

    def on_bad(self, e) -> None:
        if not self.done:  # the run's figures are out: nothing more is looked at
            self.agent.event("metrics.bad_message", str(e), severity="warning")

    # -- feeding ----------------------------------------------------------------------------------
    def advance(self) -> None:
        if self.k is None and not self.start():
            return
        self.feed()
        if self.k == self.n and self.n in self.levels:
            self.finish()

    def start(self) -> bool:
        """Start at the first sample with both its levels and its reference (False: none yet)."""
        k = self.join.first_common()
        if k is None:
            if len(self.levels) > 10_000 or len(self.refs) > 10_000:  # nothing pairs up: keep the newest only
                self.join.forget_oldest_half()
            return False
        self.k = self.k0 = k
        self.join.done(k - 1)
        if k:
            self.agent.event("metrics.partial", f"joined mid-run: metrics from sample {k} on (partial)",
                             severity="warning", seq=k, t=self.levels[k].t, data={"from_seq": k})
        return True

    def feed(self) -> None:
        """Feed every sample whose levels, next levels (u applied) and reference are in. A realtime
        sample lost on the way (a router restart, a pulled cable) never comes: once a sample
        GAP_WAIT_S later is in, or the run's last one, the missing ones are skipped and reported."""
        levels, refs, n, gap_wait = self.levels, self.refs, self.n, self.gap_wait
        while (k := self.k) < n:
            if k in levels and (k + 1) in levels and k in refs:
                if self.gap_from is not None:
                    self.agent.event("metrics.gap", f"samples {self.gap_from}..{k - 1} never came: not in the figures",
                                     severity="warning", seq=k, t=levels[k].t,
                                     data={"from_seq": self.gap_from, "to_seq": k - 1})
                    self.gap_from = None
                lv, nxt = levels[k], levels[k + 1]
                try:
                    self.kern.update(lv.t, lv.h1, lv.h2, refs[k], nxt.u_applied)
                except (ValueError, ArithmeticError) as e:  # a sample the kernel cannot take: skipped, counted
                    self.bad_samples += 1
                    self.agent.event("metrics.bad_sample", f"sample {k} skipped: {type(e).__name__}: {e}",
                                     severity="warning", seq=k, t=lv.t, data={"bad_samples": self.bad_samples})
            elif (self.newest > k + gap_wait or n in levels) and \
                    (self.newest_ref > k + gap_wait or self.newest_ref >= n - 1):
                self.gap_from = k if self.gap_from is None else self.gap_from
            else:
                return
            self.join.done(k)  # sample k is handled: forgotten (and dropped if it still comes)
            self.k = k = k + 1
            if k % self.every == 0 and k < n:
                self.pub.put(encode(self.snapshot()))

    def snapshot(self, final: bool = False):
        m = self.kern.snapshot(seq=self.k - 1, final=final)
        return msgspec.structs.replace(m, from_seq=self.k0) if self.k0 else m

    def finish(self) -> None:
        final = self.snapshot(final=True)
        self.pub.put(encode(final))
        self.agent.log.info("final metrics%s: iae %.3f cm·s, u %s..%s V", f" (from sample {self.k0})" if self.k0
                            else "", final.iae_cm_s, final.u_min_v, final.u_max_v)
        self.done = True


def body(agent: Agent) -> None:
    feed = MetricsFeed(agent)
    agent.on(Stream.LEVELS, feed.on_levels, batched=True, check=feed.check_levels, on_bad=feed.on_bad)
    agent.on(Stream.REFERENCE, feed.on_reference, batched=True, check=feed.check_reference, on_bad=feed.on_bad)
    feed.pub = agent.publisher(Stream.METRICS)
    agent.ready()
    agent.serve()


AGENT = AgentKind("metrics", MetricsAgentConfig, body, final_metrics=True, publishes=("metrics",))
