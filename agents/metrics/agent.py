"""The metrics agent: streams :class:`agents.metrics.kernel.MetricsKernel` over its rig's samples,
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
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta

from agents.metrics.kernel import MetricsKernel
from agents.runtime.agent import Agent
from agents.runtime.registry import AgentKind
from twotank_msgs.codec import BadMessage, Decoder, encode
from twotank_msgs.keys import Stream

#: A sample still missing when one this much later (experiment time, s) has arrived is taken as lost.
GAP_WAIT_S = 2.0


class MetricsAgentConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The metrics agent: publishes running metrics every ``period_s`` of experiment time and the
    final ones at the end of the run."""

    kind: Literal["metrics"] = "metrics"
    period_s: Annotated[float, Meta(gt=0.0)] = 10.0
    host: str = ""


def body(agent: Agent) -> None:
    scen = agent.scenario
    n = scen.n_samples
    kern = MetricsKernel.from_scenario(scen)
    agent.subscribe_batched(Stream.LEVELS)
    agent.subscribe_batched(Stream.REFERENCE)
    pub = agent.publisher(Stream.METRICS)
    agent.ready()
    every = max(1, int(round(agent.config.period_s / scen.ts_s)))
    dec_lv, dec_ref = Decoder(Stream.LEVELS), Decoder(Stream.REFERENCE)
    levels: dict[int, object] = {}
    refs: dict[int, float] = {}
    k: int | None = None  # next sample to feed (None: not started yet)
    k0 = 0  # first sample fed (> 0: joined mid-run, partial figures)
    done = False

    gap_wait = max(10, int(round(GAP_WAIT_S / scen.ts_s)))  # samples
    newest = newest_ref = -1  # newest levels / reference seq seen (both must have moved past a gap)
    gap_from = None  # first sample of a gap being skipped

    def snapshot(final: bool = False):
        m = kern.snapshot(seq=k - 1, final=final)
        return msgspec.structs.replace(m, from_seq=k0) if k0 else m

    while not agent.stopping:
        item = agent.get(0.5)
        if item is None or done:
            continue
        tag = item[0]
        try:
            if tag == "levels":
                lv = dec_lv.decode(item[1])
                if abs(lv.t - lv.seq * scen.ts_s) > 0.5 * scen.ts_s:  # no sample of this rig's plant
                    raise BadMessage("levels", f"t = {lv.t} s does not match seq {lv.seq} (Ts = {scen.ts_s} s)",
                                     len(item[1]))
                if k is None or lv.seq >= k:
                    levels[lv.seq] = lv
            elif tag == "reference":
                r = dec_ref.decode(item[1])
                if k is None or r.seq >= k:
                    refs[r.seq] = r.r
            else:
                continue
        except BadMessage as e:
            agent.event("metrics.bad_message", str(e), severity="warning")
            continue
        if k is None:  # start at the first sample with both its levels and its reference
            both = levels.keys() & refs.keys()
            if not both:
                if len(levels) > 10_000 or len(refs) > 10_000:  # nothing pairs up: keep the newest only
                    for d in (levels, refs):
                        for s in sorted(d)[:len(d) // 2]:
                            del d[s]
                continue
            k = k0 = min(both)
            for d in (levels, refs):
                for s in [s for s in d if s < k]:
                    del d[s]
            if k0:
                agent.event("metrics.partial", f"joined mid-run: metrics from sample {k0} on (partial)",
                            severity="warning", seq=k0, t=levels[k0].t, data={"from_seq": k0})
        # Feed every sample whose levels, next levels (u applied) and reference are in. A realtime
        # sample lost on the way (a router restart, a pulled cable) never comes: once a sample
        # GAP_WAIT_S later is in, or the run's last one, the missing ones are skipped and reported.
        newest = max(newest, max(levels, default=-1))
        newest_ref = max(newest_ref, max(refs, default=-1))
        while k < n:
            if k in levels and (k + 1) in levels and k in refs:
                if gap_from is not None:
                    agent.event("metrics.gap", f"samples {gap_from}..{k - 1} never came: not in the figures",
                                severity="warning", seq=k, t=levels[k].t, data={"from_seq": gap_from, "to_seq": k - 1})
                    gap_from = None
                lv, nxt = levels.pop(k), levels[k + 1]
                try:
                    kern.update(lv.t, lv.h1, lv.h2, refs.pop(k), nxt.u_applied)
                except ValueError as e:  # a sample the kernel cannot take (out of order): skipped, reported
                    agent.event("metrics.bad_sample", f"sample {k} skipped: {e}", severity="warning", seq=k, t=lv.t)
            elif (newest > k + gap_wait or n in levels) and (newest_ref > k + gap_wait or newest_ref >= n - 1):
                levels.pop(k, None)
                refs.pop(k, None)
                gap_from = k if gap_from is None else gap_from
            else:
                break
            k += 1
            if k % every == 0 and k < n:
                pub.put(encode(snapshot()))
        if k == n and n in levels:
            final = snapshot(final=True)
            pub.put(encode(final))
            agent.log.info("final metrics%s: iae %.3f cm·s, u %s..%s V", f" (from sample {k0})" if k0 else "",
                           final.iae_cm_s, final.u_min_v, final.u_max_v)
            done = True


AGENT = AgentKind("metrics", MetricsAgentConfig, body, final_metrics=True)
