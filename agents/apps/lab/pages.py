"""What each page shows, as plain data for its template (:mod:`.web` renders them), and the
parsing of the submission and instructor forms."""

from __future__ import annotations

import json
import time
from pathlib import Path

from agents.apps.lab.runner import exp_dir
from agents.apps.lab.service import Lab, Refused, Who
from agents.apps.results.report import PLATEAU_COLS, RUN_COLS, fmt
from agents.kernels.laws import get as law_of, names as law_names

#: Figures of ``twotank report``, in the order the page shows them (then the disturbances').
FIGURES = ("fig_levels.svg", "fig_pump.svg", "fig_error.svg")


def brief(e: dict) -> dict:
    """An experiment as the lists and the API show it."""
    spec = json.loads(e["spec"])
    return {"id": e["id"], "user": e["user_name"], "target": e["target"], "scenario": spec["scenario"],
            "law": spec["law"] or f"file {spec['law_file']}", "state": e["state"], "submitted": e["submitted"],
            "started": e["started"], "ended": e["ended"], "message": e["message"]}


def when(t: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t)) if t else ""


def experiments(lab: Lab, who: Who) -> dict:
    """The experiments page: the form's choices, the user's (an instructor: everyone's) experiments, the queues."""
    mine = [brief(e) for e in lab.store.experiments(None if who.instructor else who.id, limit=300)]
    queues = []
    active = [brief(e) for e in lab.store.experiments(states=("gating", "running"), limit=1000)]
    down = lab.store.maintenance()
    for name, res in lab.targets.items():
        n, ids = lab.store.queued_of(name, who.id)
        queues.append({"name": name, "label": res.target.label or name, "kind": res.target.kind,
                       "maintenance": down.get(name), "queued": n, "mine": ids,
                       "running": [r if who.instructor or r["user"] == who.name else {**r, "user": "another user"}
                                   for r in active if r["target"] == name]})
    laws = {n: sorted(set(law_of(n).gains.__struct_fields__) - {"law"}) for n in lab.cfg.laws if n in law_names()}
    return {"mine": mine, "queues": queues, "laws": laws, "scenarios": lab.cfg.scenarios, "when": when,
            "targets": lab.targets, "limits": lab.cfg.limits}


def fields_of_form(form) -> dict:
    """The submission form → Spec's fields (Refused 400 naming a field that does not parse)."""
    out: dict = {"scenario": str(form.get("scenario", "")), "target": str(form.get("target", "")),
                 "law": str(form.get("law", "")), "note": str(form.get("note", ""))[:500]}
    try:
        if str(form.get("duration_s", "")).strip():
            out["duration_s"] = float(str(form.get("duration_s")))
        gains = {}
        for line in str(form.get("gains", "")).replace(",", "\n").splitlines():
            if line.strip():
                k, sep, v = line.partition("=")
                if not sep:
                    raise ValueError(f"gains: {line.strip()!r} is not NAME = VALUE")
                gains[k.strip()] = float(v)
        out["gains"] = gains
        pts = []
        for line in str(form.get("points", "")).replace(";", "\n").splitlines():
            if line.strip():
                t, _, h = line.replace(",", " ").strip().partition(" ")
                pts.append((float(t), float(h)))
        if pts:
            out["points"] = pts
    except ValueError as e:
        raise Refused(400, f"experiment: {e}") from None
    return out


def _metrics(summary: dict) -> tuple[list, list, list]:
    runs = summary.get("runs") or []
    if not runs:
        return [], [], []
    m = runs[0].get("metrics") or {}
    rows = [(label, fmt(m.get(k))) for k, label in RUN_COLS]
    head = [label for _, label in PLATEAU_COLS]
    plateaus = [[fmt(p.get(k)) for k, _ in PLATEAU_COLS] for p in m.get("plateaus") or []]
    return rows, head, plateaus


def _files(d: Path) -> list[str]:
    run = d / "run"
    names = sorted(p.name for p in run.glob("*") if p.is_file() and p.suffix in (".rrd", ".mcap", ".npz"))
    names += [n for n in ("summary.json", "manifest.json", "events.jsonl", "report.md") if (run / n).is_file()]
    if (d / "law.py").is_file():
        names.append("law.py")
    return names


def experiment(lab: Lab, who: Who, e: dict) -> dict:
    """An experiment's page: what was asked, its state, and once it ran, its results."""
    spec = json.loads(e["spec"])
    d = exp_dir(lab.data_dir, e["id"])
    status = lab.status(e, make=True)
    out = {"e": e, "spec": spec, "status": status, "when": when, "target": lab.targets.get(e["target"]),
           "owner": e["user_id"] == who.id, "csrf": who.session["csrf"] if who.session else "",
           "files": _files(d), "figures": [], "metrics": [], "plateau_head": [], "plateaus": [], "manifest": ""}
    summary_path = d / "run" / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        out["metrics"], out["plateau_head"], out["plateaus"] = _metrics(summary)
        out["run_status"] = summary.get("status", "")
        out["manifest"] = json.dumps(summary.get("manifest", {}), indent=2)[:200000]
        run = d / "run"
        figs = [f for f in FIGURES if (run / f).is_file()] + sorted(p.name for p in run.glob("fig_disturbance_*.svg"))
        out["figures"] = figs
    return out


def admin(lab: Lab, who: Who) -> dict:
    """The instructor's page: accounts and their quotas, rigs and their maintenance, the queue."""
    now = time.time()
    users = []
    for u in lab.store.users():
        n, _ = lab.store.count_since(u["id"], now - 86400)
        _, s = lab.store.count_since(u["id"], now - 7 * 86400, rig_only=True)
        users.append({**u, "today": n, "rig_min": s / 60.0})
    rigs = [{"name": n, "label": r.target.label or n, "maintenance": lab.store.maintenance().get(n)}
            for n, r in lab.targets.items() if r.is_rig]
    return {"users": users, "rigs": rigs, "queue": [brief(e) for e in lab.store.queue()], "quota": lab.cfg.quota,
            "csrf": who.session["csrf"] if who.session else ""}


def admin_action(lab: Lab, what: str, form) -> None:
    """``quota`` (user, experiments_per_day, rig_minutes_per_week; empty: the lab's default) or
    ``maintenance`` (rig, on, note)."""
    if what == "quota":
        u = lab.store.user_by_name(str(form.get("user", "")))
        if u is None:
            raise Refused(404, f"no user {form.get('user', '')!r}")
        try:
            per_day = int(form["experiments_per_day"]) if str(form.get("experiments_per_day", "")).strip() else None
            mins = float(form["rig_minutes_per_week"]) if str(form.get("rig_minutes_per_week", "")).strip() else None
        except ValueError as e:
            raise Refused(400, f"quota: {e}") from None
        if (per_day is not None and per_day < 0) or (mins is not None and not 0 <= mins <= 10080):
            raise Refused(400, "quota: experiments per day ≥ 0, rig minutes per week 0..10080")
        lab.store.set_quota(u["id"], per_day, mins)
    elif what == "maintenance":
        rig = str(form.get("rig", ""))
        if rig not in lab.targets or not lab.targets[rig].is_rig:
            raise Refused(404, f"no rig {rig!r}")
        lab.store.set_maintenance(rig, form.get("on") == "1", str(form.get("note", ""))[:200])
        lab.runner.wake.set()
    else:
        raise Refused(404, f"no instructor action {what!r}")
