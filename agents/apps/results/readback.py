"""A recording read back: the recorder's ``.mcap`` archive as the one result type
(:class:`agents.core.result.Result`), one per rig — the same fields, with the same values, as the
launcher's ``<rig>.npz`` of that run (both come from the bus's messages through
:func:`agents.core.result.from_bus`).

Per rig: ``levels`` give t_s, h1_cm, h2_cm (the readings) and, from sample k+1's ``u_applied``,
u_applied_v of sample k; ``reference`` the reference; ``disturbance`` q_in_cm3_s and
outlet1_scale; ``controller`` the law, its internals and u_cmd_v (the command the rig's
controller reported for sample k: the archive does not say which agent is the controller, and
only the controller publishes that stream, so a stranger's pump commands never count as the
law's). N is the last levels sample archived; a sample the archive lacks is NaN (an archive cut
short by a killed recorder is read up to its cut). Ts comes from the plant's stamps (t = seq·Ts).
I/O module (the archive reader); no Zenoh.
"""

from __future__ import annotations

from pathlib import Path

from agents.core.result import Result, from_bus
from agents.shells.recorder import archive
from twotank_msgs.codec import BadMessage, Decoder

#: The streams a Result is made of.
STREAMS = ("levels", "reference", "disturbance", "controller")


def read_results(path: str | Path, rig: str | None = None) -> list[Result]:
    """The Result of every rig of the archive ``path`` that has levels (or only ``rig``), in rig
    order. ValueError naming the file for an unreadable archive, one without levels, or a rig it
    does not have."""
    path = Path(path)
    decoders = {s: Decoder(s) for s in STREAMS}
    by_rig: dict[str, dict[str, dict[int, object]]] = {}
    md: dict = {}
    try:
        for rec in archive.iter_records(path, md):
            if rec.is_liveliness:
                continue
            parts = rec.key.split("/")
            if len(parts) != 3 or parts[2] not in decoders:
                continue
            try:
                msg = decoders[parts[2]].decode(rec.data)
            except BadMessage:
                continue  # garbage on the bus: recorded, not measured
            by_rig.setdefault(parts[1], {s: {} for s in STREAMS})[parts[2]][msg.seq] = msg  # the last copy wins
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from None
    rigs = sorted(r for r, st in by_rig.items() if st["levels"])
    if rig is not None:
        if rig not in rigs:
            raise ValueError(f"{path}: no levels of rig {rig!r} (it has: {', '.join(rigs) or 'none'})")
        rigs = [rig]
    if not rigs:
        raise ValueError(f"{path}: no levels in the archive")
    scenario = str(md.get("metadata", {}).get("scenario", ""))
    return [_result(path, name, by_rig[name], scenario) for name in rigs]


def _result(path: Path, rig: str, st: dict[str, dict[int, object]], scenario: str) -> Result:
    lv = st["levels"]
    n = max(lv)  # the last sample N (levels 0..N; inputs 0..N-1)
    res = from_bus(n, lv, st["reference"], {k: m.u for k, m in st["controller"].items()}, st["disturbance"],
                   st["controller"])
    k_last = max((k for k in lv if k > 0), default=0)
    # the plant side stamps t = seq·Ts: Ts back from the latest sample, to 12 digits
    res.ts_s = float(f"{lv[k_last].t / k_last:.12g}") if k_last else 0.0
    res.scenario, res.rig, res.source = scenario, rig, str(path)
    return res


__all__ = ["read_results"]
