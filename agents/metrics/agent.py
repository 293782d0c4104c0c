"""The metrics agent: streams :class:`agents.metrics.kernel.MetricsKernel` over its rig's samples,
publishes ``metrics`` every ``period_s`` of experiment time and the final figures (``final`` true)
once the plant's last sample N has been seen.

Sample k is fed as (t_k, h1_k, h2_k, r_k, u_k) for k = 0..N-1 — the in-process simulator's
order — with h1, h2 from ``levels`` k, r from ``reference`` k and u_k the voltage the plant
actually applied over [t_k, t_k+1), which ``levels`` k+1 carries (``u_applied``): the figures
are those of what the pump did, after safety, not of what was commanded. Off the critical path:
the agent only listens, and buffers by seq whatever arrives first.
"""

from __future__ import annotations

from agents.metrics.kernel import MetricsKernel
from agents.runtime.agent import Agent, run_agent
from twotank_msgs.codec import BadMessage, Decoder, encode
from twotank_msgs.keys import Stream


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
    k = 0  # next sample to feed
    done = False
    while not agent.stopping:
        item = agent.get(0.5)
        if item is None or done:
            continue
        tag = item[0]
        try:
            if tag == "levels":
                lv = dec_lv.decode(item[1])
                if lv.seq >= k:
                    levels[lv.seq] = lv
            elif tag == "reference":
                r = dec_ref.decode(item[1])
                if r.seq >= k:
                    refs[r.seq] = r.r
            else:
                continue
        except BadMessage as e:
            agent.event("metrics.bad_message", str(e), severity="warning")
            continue
        # Feed every sample whose levels, next levels (u applied) and reference are in.
        while k < n and k in levels and (k + 1) in levels and k in refs:
            lv, nxt = levels.pop(k), levels[k + 1]
            kern.update(lv.t, lv.h1, lv.h2, refs.pop(k), nxt.u_applied)
            if (k + 1) % every == 0 and k + 1 < n:
                pub.put(encode(kern.snapshot()))
            k += 1
        if k == n and n in levels:
            final = kern.snapshot(final=True)
            pub.put(encode(final))
            agent.log.info("final metrics: iae %.3f cm·s, u %s..%s V", final.iae_cm_s, final.u_min_v, final.u_max_v)
            done = True


def main(argv: list[str]) -> int:
    return run_agent("metrics", argv, body)
