"""The run manifest: what was run, written into ``summary.json`` and into the recording.

A rig run must say what it was: which code (project version, git commit), which files (the deploy
file, the scenarios, gains, model, law and rig files: each with its SHA-256 and, up to
:data:`MAX_EMBED_BYTES`, its text), which rigs with which plant side, firmware, calibration and
model, the laws' gains, on which hosts, when, by whom and why (the operator's name and notes).
:func:`build_manifest` computes it from a loaded deploy file (no Zenoh, no Rerun: plain data, JSON
ready), from the files as the loader read them (:meth:`agents.bus.deploy.Loaded.files`: nothing is
read again here); ``twotank run`` writes it to ``DIR/manifest.json`` before any agent starts, hands it to the
recorders (``--manifest``: Rerun recording properties and an MCAP metadata record), and puts it in
``summary.json`` (section ``manifest``) at the end, with the firmware each board reported in its
hello (the rig bridge's ``serial.connected`` event: :func:`firmware_of`). A recorder started on
its own builds one from its deploy file. :func:`flat` gives the str → str form both recordings
carry; :func:`format_lines` the text ``twotank report`` prints.

Fields (``manifest_version`` 1): ``project`` {name, version, wire_schema, git_commit, git_dirty}
(git_commit "unknown" when not run from a git checkout, git_dirty null then); ``started``
{wall_time (Unix s), utc (ISO 8601)}; ``operator`` {name, notes}; ``command`` (argv or null);
``overrides`` (the ``--set`` items); ``deploy`` {path, sha256}; ``files`` [{role, path, sha256,
bytes, content (null above the embed limit or when unreadable)}]; ``rigs`` [{name, scenario,
scenario_file, plant_side (the clock agent's kind: "plant" = simulated, "rig" = the bridge),
firmware ("none" for a simulated rig, null until the board's hello, else "MAJOR.MINOR.PATCH"),
calibration (rig file path, sha256, per-sensor gains/offsets; null for a simulated rig),
model_file / plant_file (path + sha256, or null for a preset), controllers [{agent, law, gains
(every field of a registered law's; a law file's as given — the scenario's table, its gains file,
the deploy's ``gains`` — since it runs only in its controller, its defaults are the file's),
law_file (path + sha256 of a law file, or null for a registered law)}]}];
``hosts`` {written_by, agents: {"rig/name": host}}; ``gate`` (the safety gate, or null) {mode ("on",
or "off": ``--gate off``), state ("passed", "refused", "off", "not needed"), rigs (those gated),
criteria (the deploy file's ``[gate]``), verdict (null when none ran, else {passed, reasons,
figures, gate})}.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import socket
import subprocess
import time
from pathlib import Path
from typing import Any, Iterable

import msgspec

from agents.core.config import MAX_EMBED_BYTES, FileRef
from agents.core.paths import ROOT
from twotank_msgs import SCHEMA_VERSION

MANIFEST_VERSION = 1
UNKNOWN = "unknown"


def project_version() -> str:
    """The installed distribution's version (``twotank-lab``), "unknown" if not installed."""
    # lazy: importlib.metadata costs ~25 ms of start-up, and only building a manifest needs it
    # (the recorder agent imports this module for reading one)
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("twotank-lab")
    except PackageNotFoundError:
        return UNKNOWN


def git_state(root: str | Path = ROOT, timeout_s: float = 5.0) -> dict[str, Any]:
    """{"git_commit": HEAD's hash or "unknown", "git_dirty": tracked files changed (bool) or None}
    of the checkout at ``root``; "unknown" when it is none, or git is missing or too slow."""
    def git(*args):
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=timeout_s,
                              stdin=subprocess.DEVNULL)

    try:
        head = git("rev-parse", "--verify", "HEAD")
        if head.returncode != 0:
            return {"git_commit": UNKNOWN, "git_dirty": None}
        st = git("status", "--porcelain", "--untracked-files=no")
        return {"git_commit": head.stdout.strip(), "git_dirty": bool(st.stdout.strip()) if st.returncode == 0 else None}
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": UNKNOWN, "git_dirty": None}


def file_entry(path: str | Path, role: str) -> dict[str, Any]:
    """One file of the run read now (a file no loader read): role, absolute path, SHA-256 (hex),
    size (bytes) and its text (None above :data:`MAX_EMBED_BYTES`); a file that cannot be read has
    sha256 None and an ``error``."""
    p = Path(path).resolve()
    try:
        data = p.read_bytes()
    except OSError as e:
        return {"role": role, "path": str(p), "sha256": None, "bytes": None, "content": None,
                "error": e.strerror or str(e)}
    return ref_entry(FileRef.of(p, role, data))


def ref_entry(ref: FileRef, role: str | None = None) -> dict[str, Any]:
    """The manifest's entry of a file as its loader read it (``role``: instead of the loader's)."""
    return {"role": role or ref.role, "path": ref.path, "sha256": ref.sha256, "bytes": ref.bytes,
            "content": ref.content}


def _ref(entry: dict[str, Any] | FileRef | None) -> dict[str, Any] | None:
    if isinstance(entry, FileRef):
        return {"path": entry.path, "sha256": entry.sha256}
    return None if entry is None else {"path": entry["path"], "sha256": entry["sha256"]}


def _add(files: dict[str, dict], ref: FileRef, role: str | None = None) -> dict[str, Any]:
    """The entry of ``ref`` in ``files`` (by path; the first role kept)."""
    return files.setdefault(ref.path, ref_entry(ref, role))


def _controllers(loaded, rig: str) -> list[dict[str, Any]]:
    out = []
    scen = loaded.scenarios[rig]
    for a in loaded.rig_agents(rig):
        law_gains = getattr(a.config, "law_gains", None)
        if a.kind != "controller" or law_gains is None:
            continue
        law_file = next((f for f in a.files if f.role == "law file"), None)
        if law_file is not None:  # read, not run, here: its name as its source says it, the gains given
            name = law_file.facts.get("law", "")
            gains = {"law": name, **getattr(scen.controllers.get(name), "fields", {})}
        else:
            spec, typed = law_gains(scen)
            name, gains = spec.name, msgspec.to_builtins(typed)
        out.append({"agent": a.name, "law": name, "gains": gains, "law_file": _ref(law_file)})
    return out


def _calibration(loaded, rig: str, files: dict[str, dict]) -> dict[str, Any] | None:
    """The rig file (and its calibration) of the rig's clock agent when it is a bridge with one,
    as the deploy loader read it; None for a simulated rig."""
    clock = loaded.clock(rig)
    if clock is None or clock.kind == "plant":
        return None
    ref = next((f for f in clock.files if f.role == "rig file (calibration)"), None)
    if ref is None:
        return {"path": None, "sha256": None, "note": "no rig file: the paper's calibration (built-in defaults)"}
    _add(files, ref)
    cal = ref.facts.get("calibration", {})
    return {**_ref(ref), **({k: v for k, v in cal.items() if isinstance(v, dict)})}


def _model_refs(scen, by_path: dict[str, FileRef], files: dict[str, dict]) -> dict[str, Any]:
    """model_file (what the laws assume) and plant_file (the simulated plant), path + sha256 or None."""
    out = {}
    model = scen.model if scen.model is not None else scen.plant
    for key, spec, role in (("model_file", model, "model"), ("plant_file", scen.plant, "plant model")):
        f = getattr(spec, "file", "")
        ref = by_path.get(str(Path(f).resolve())) if f else None
        out[key] = _ref(_add(files, ref, role)) if ref is not None else None
    out["model_preset"] = None if getattr(model, "file", "") else (getattr(model, "preset", None) or "paper-fit")
    return out


def _rig_entry(loaded, rig, files: dict[str, dict]) -> dict[str, Any]:
    scen = loaded.scenarios[rig.name]
    own = loaded.scenario_files.get(rig.name, ())
    sref = next((f for f in own if f.role == "scenario"), None)
    clock = loaded.clock(rig.name)
    side = clock.kind if clock is not None else None
    return {"name": rig.name, "scenario": scen.name, "scenario_file": _ref(_add(files, sref)) if sref else None,
            "plant_side": side, "firmware": "none" if side == "plant" else None,
            "calibration": _calibration(loaded, rig.name, files), **_model_refs(scen, {f.path: f for f in own}, files),
            "controllers": _controllers(loaded, rig.name)}


def _hosts(loaded, here: str, host: str | None) -> dict[str, Any]:
    """Where each agent runs: its table's ``host``, else this host when this launcher starts it."""
    agents = {}
    for a in loaded.agents:
        named = getattr(a.config, "host", "") or ""
        agents[f"{a.rig}/{a.name}"] = named or (here if host is None else UNKNOWN)
    return {"written_by": here, "agents": agents}


def build_manifest(loaded, *, overrides: Iterable[str] = (), operator: str = "", notes: Iterable[str] = (),
                   started: float | None = None, command: list[str] | None = None,
                   host: str | None = None, gate: dict[str, Any] | None = None) -> dict[str, Any]:
    """The manifest of a run of ``loaded`` (an :class:`agents.bus.deploy.Loaded`) with the
    ``--set`` ``overrides``, by ``operator`` with ``notes``, started at ``started`` (Unix s;
    default now); ``host``: the ``twotank run --host`` of a lab across hosts (None: every agent
    here); ``gate``: the safety gate's entry (mode, state, criteria, verdict), None when no gate
    was considered. JSON-ready builtins (see the module docstring for every field)."""
    started = float(started) if started is not None else _now()
    here = socket.gethostname()
    files: dict[str, dict] = {}
    dep = _add(files, loaded.deploy_file) if loaded.deploy_file is not None else file_entry(loaded.path, "deploy")
    files.setdefault(dep["path"], dep)
    rigs = [_rig_entry(loaded, r, files) for r in loaded.deploy.rigs]
    for ref in loaded.files():  # the gains and law files, and any other the loader read
        _add(files, ref)
    return {"manifest_version": MANIFEST_VERSION,
            "project": {"name": "twotank-lab", "version": project_version(), "wire_schema": SCHEMA_VERSION,
                        **git_state()},
            "started": {"wall_time": started, "utc": utc(started)},
            "operator": {"name": operator or UNKNOWN, "notes": [str(n) for n in notes]},
            "command": list(command) if command is not None else None,
            "overrides": list(overrides), "mode": loaded.deploy.mode, "deploy": _ref(dep),
            "files": list(files.values()), "rigs": rigs, "hosts": _hosts(loaded, here, host), "gate": gate}


def _now() -> float:
    return time.time()


def utc(wall_time: float) -> str:
    """Unix seconds → ISO 8601 UTC, to the millisecond ("2026-12-16T18:10:21.123Z")."""
    d = _dt.datetime.fromtimestamp(wall_time, _dt.timezone.utc)
    return d.strftime("%Y-%m-%dT%H:%M:%S.") + f"{d.microsecond // 1000:03d}Z"


def fw_version(code: int) -> str:
    """The hello's firmware number (major·10000 + minor·100 + patch) as "MAJOR.MINOR.PATCH"."""
    return f"{code // 10000}.{code // 100 % 100}.{code % 100}"


def firmware_of(events) -> dict[str, str]:
    """rig → the firmware its board reported, from the rig bridges' ``serial.connected`` events
    (``(rig, Event)`` pairs: ``data.fw_version``, else ``data.fw`` formatted; the latest hello
    wins: a board swapped mid-run shows as its last)."""
    out = {}
    for rig, ev in events:
        if ev.kind != "serial.connected":
            continue
        given, fw = ev.data.get("fw_version"), ev.data.get("fw")
        if isinstance(given, str) and given:
            out[rig] = given
        elif isinstance(fw, int) and not isinstance(fw, bool) and fw >= 0:
            out[rig] = fw_version(fw)
    return out


def with_firmware(manifest: dict[str, Any], firmware: dict[str, str]) -> dict[str, Any]:
    """The manifest with each rig's ``firmware`` set from ``firmware`` (rig → version)."""
    rigs = [{**r, "firmware": firmware[r["name"]]} if r["name"] in firmware else r for r in manifest.get("rigs", [])]
    return {**manifest, "rigs": rigs}


def read_manifest(path: str | Path) -> dict[str, Any]:
    """A manifest written as JSON (``DIR/manifest.json``); ValueError naming the file otherwise."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable manifest ({e})") from None
    if not isinstance(doc, dict) or "manifest_version" not in doc:
        raise ValueError(f"{path}: not a manifest (no manifest_version)")
    return doc


def write_manifest(path: str | Path, manifest: dict[str, Any]) -> Path:
    p = Path(path)
    p.write_bytes(msgspec.json.format(msgspec.json.encode(manifest), indent=2) + b"\n")
    return p


def flat(manifest: dict[str, Any]) -> dict[str, str]:
    """The manifest as str → str (MCAP metadata; Rerun properties): the main fields one per key,
    and the whole manifest as JSON under ``manifest_json``."""
    pr, rigs = manifest.get("project", {}), manifest.get("rigs", [])

    def per_rig(fn):
        return "; ".join(f"{r['name']}: {fn(r)}" for r in rigs)

    return {"manifest_version": str(manifest.get("manifest_version")), "project_version": str(pr.get("version")),
            "git_commit": str(pr.get("git_commit")), "git_dirty": str(pr.get("git_dirty")).lower(),
            "started_utc": str(manifest.get("started", {}).get("utc")),
            "operator": str(manifest.get("operator", {}).get("name")),
            "notes": "\n".join(manifest.get("operator", {}).get("notes", [])),
            "deploy": f"{(manifest.get('deploy') or {}).get('path')} sha256:{(manifest.get('deploy') or {}).get('sha256')}",
            "rigs": ", ".join(r["name"] for r in rigs),
            "scenarios": per_rig(lambda r: f"{r['scenario']} sha256:{(r.get('scenario_file') or {}).get('sha256')}"),
            "plant_side": per_rig(lambda r: r.get("plant_side")),
            "firmware": per_rig(lambda r: r.get("firmware")),
            "calibration": per_rig(lambda r: _path_hash(r.get("calibration"))),
            "model_file": per_rig(lambda r: _path_hash(r.get("model_file")) if r.get("model_file")
                                  else f"preset {r.get('model_preset')}"),
            "gains": per_rig(lambda r: ", ".join(f"{c['law']} {json.dumps(c['gains'], sort_keys=True)}"
                                                 for c in r.get("controllers", [])) or "no controller"),
            "hosts": ", ".join(sorted(set(manifest.get("hosts", {}).get("agents", {}).values()))),
            "manifest_json": json.dumps(manifest, sort_keys=True)}


def _path_hash(ref) -> str:
    if not ref:
        return "none"
    return f"{ref.get('path')} sha256:{ref.get('sha256')}"


def format_lines(manifest: dict[str, Any]) -> list[str]:
    """The manifest as short text lines (``twotank report``): one fact per line."""
    f = flat(manifest)
    dirty = manifest.get("project", {}).get("git_dirty")
    lines = [f"twotank-lab {f['project_version']}, commit {f['git_commit']}"
             f"{' (with uncommitted changes)' if dirty else ''}",
             f"started {f['started_utc']} by {f['operator']} on {f['hosts'] or UNKNOWN}",
             f"deploy {f['deploy']}"]
    if manifest.get("overrides"):
        lines.append("overrides " + " ".join(manifest["overrides"]))
    for r in manifest.get("rigs", []):
        lines.append(f"rig {r['name']}: scenario {r['scenario']} "
                     f"(sha256:{(r.get('scenario_file') or {}).get('sha256', '')[:12]}), plant side {r.get('plant_side')}, "
                     f"firmware {r.get('firmware') if r.get('firmware') is not None else 'not reported'}")
        if r.get("calibration"):
            lines.append(f"  calibration {_path_hash(r['calibration'])}")
        lines.append("  model " + (_path_hash(r["model_file"]) if r.get("model_file") else f"preset {r.get('model_preset')}"))
        for c in r.get("controllers", []):
            lines.append(f"  {c['agent']}: {c['law']} {json.dumps(c['gains'], sort_keys=True)}")
            if c.get("law_file"):
                lines.append(f"  {c['agent']}: law file {_path_hash(c['law_file'])}")
    g = manifest.get("gate")
    if isinstance(g, dict):
        v = g.get("verdict") or {}
        lines.append(f"safety gate {g.get('state')}" + (f": {v.get('gate')}" if v.get("gate") else "")
                     + ("" if g.get("mode") != "off" else " (--gate off: not run)"))
        lines += [f"  gate: {r}" for r in v.get("reasons", [])]
    for n in manifest.get("operator", {}).get("notes", []):
        lines.append(f"note: {n}")
    return lines


__all__ = ["MANIFEST_VERSION", "build_manifest", "file_entry", "ref_entry", "firmware_of", "flat", "format_lines", "fw_version",
           "git_state", "project_version", "read_manifest", "utc", "with_firmware", "write_manifest"]
