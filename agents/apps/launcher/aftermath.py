"""The outputs of a run whose launcher did not write them (killed, its host gone): ``summary.json``,
``<rig>.npz`` and ``events.jsonl`` rebuilt from the run's directory — its ``manifest.json`` (the
deploy file and the ``--set`` overrides it ran with) and its recorders' archives (``*.mcap``, read up
to their last flush) — through the code a finished run writes them with (:mod:`.outputs`).

What ``twotank export RUN_DIR --summary`` does, and the launcher's guard (:mod:`.guard`) after a
launcher's death. The status says why and when: ``aborted: launcher lost at t = 12.3 s`` (the last
sample the archive holds), unless the caller says otherwise.
"""

from __future__ import annotations

from pathlib import Path

from agents.apps.launcher.collector import STREAMS, Collector
from agents.apps.launcher.outputs import write_events, write_outputs
from agents.bus.deploy import load_deploy
from agents.bus.manifest import read_manifest
from agents.core.config import ConfigError
from agents.shells.recorder import archive
from twotank_msgs import keys

LAUNCHER_LOST = "aborted: launcher lost"
#: The status of a run whose archive holds no word of its end (no agent saw the launcher go).
END_UNKNOWN = "aborted: the run's end was not recorded"
_STREAMS = {s.value for s in STREAMS}


def collect_archives(col: Collector, mcaps: list[Path]) -> tuple[int, bool]:
    """Feed ``col`` with every record of ``mcaps`` on its rigs' streams (as the launcher's trace
    would have had them); (the last receive time in ns, whether an agent reported the launcher's
    loss, the event ``launcher.lost``)."""
    last_ns, lost = 0, False
    for path in mcaps:
        for rec in archive.iter_records(path):
            if rec.is_liveliness:
                continue
            try:
                rig, stream, _ = keys.parse(rec.key)
            except ValueError:
                continue
            if rig not in col.progress or stream not in _STREAMS:
                continue
            col.ingest(rig, stream, [rec.data])
            last_ns = max(last_ns, rec.receive_ns)
            lost = lost or (stream == "events" and b"launcher.lost" in rec.data)
    return last_ns, lost


def recover_outputs(run_dir: Path, status: str | None = None) -> tuple[Path, str]:
    """Write ``run_dir``'s summary.json, traces and events.jsonl from its manifest and archives;
    (the summary's path, its status). ``status`` (default: ``aborted: launcher lost`` if an agent
    reported it, else END_UNKNOWN) gets `` at t = …`` appended (the last sample archived; without an
    archive, that none was kept). ValueError naming what is missing."""
    manifest = read_manifest(run_dir / "manifest.json")
    try:
        loaded = load_deploy(manifest["deploy"]["path"], manifest.get("overrides") or [])
    except (KeyError, TypeError) as e:
        raise ValueError(f"{run_dir / 'manifest.json'}: names no deploy file ({e})") from None
    except ConfigError as e:
        raise ValueError(f"{run_dir}: the run's deploy file no longer loads: {e}") from None
    col = Collector([r.name for r in loaded.deploy.rigs])
    mcaps = sorted(run_dir.glob("*.mcap"))
    last_ns, lost = collect_archives(col, mcaps)
    started = float(manifest.get("started", {}).get("wall_time", 0.0))
    if status is None:
        status = LAUNCHER_LOST if lost else END_UNKNOWN
    t = max(max(col.progress[r], 0) * loaded.scenarios[r].ts_s for r in col.progress)
    status = f"{status} at t = {t:.1f} s" if mcaps else f"{status} (no recorder: no sample was kept)"
    wall = max(0.0, last_ns / 1e9 - started) if last_ns and started else 0.0
    write_outputs(loaded, col, run_dir, status, wall, started - 1.0, manifest,
                  sections={"recovered_from": [p.name for p in mcaps]})
    write_events(run_dir / "events.jsonl", col.events)
    return run_dir / "summary.json", status
