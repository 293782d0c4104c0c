"""The lab service's core, under its pages: who is asking (session cookie or API token), what
they may see and do, and a submission from form or API to a queued experiment — every check
made before anything is stored, so a refused request leaves nothing behind.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec

from agents.apps.lab import auth
from agents.apps.lab.config import LabConfig, Resolved
from agents.apps.lab.experiment import LAW_FILE, Spec, SpecError, check_spec, load_checked, queue_estimate_s
from agents.apps.lab.live import LiveHub
from agents.apps.lab.products import Products
from agents.apps.lab.runner import Runner, exp_dir
from agents.apps.lab.seams import admissible, check_law
from agents.apps.lab.store import ACTIVE, Store

DAY_S, WEEK_S = 86400.0, 7 * 86400.0
#: A client address may fail this many times more logins than one user name (a class behind one NAT).
ADDRESS_FACTOR = 4


class Refused(Exception):
    """A request refused: ``status`` (HTTP) and the message for the user."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status, self.message = status, message


@dataclass
class Who:
    """The user of a request: their row, their session (None for an API token)."""

    user: dict
    session: dict | None = None

    @property
    def id(self) -> int:
        return int(self.user["id"])

    @property
    def name(self) -> str:
        return str(self.user["name"])

    @property
    def instructor(self) -> bool:
        return self.user["role"] == "instructor"


class Lab:
    """The service's state: configuration, store, dispatcher, live feeds, products, login limiter."""

    def __init__(self, cfg: LabConfig, targets: dict[str, Resolved], data_dir: Path):
        self.cfg, self.targets, self.data_dir = cfg, targets, Path(data_dir).resolve()
        self.store = Store(self.data_dir / "lab.sqlite3")
        self.hub = LiveHub()
        self.runner = Runner(cfg, targets, self.store, self.data_dir, on_end=self.ended)
        self.products = Products()
        self.limiter = auth.LoginLimiter(cfg.login.max_failures, cfg.login.window_s)
        self.addr_limiter = auth.LoginLimiter(ADDRESS_FACTOR * cfg.login.max_failures, cfg.login.window_s)
        (self.data_dir / "staging").mkdir(parents=True, exist_ok=True)

    def ended(self, eid: int) -> None:
        """An experiment's run ended: its live feed closes; a rig run's report is drawn now (someone
        is usually watching it; a simulation's when its page is first opened)."""
        self.hub.close(eid)
        e = self.store.experiment(eid)
        if e is not None and e["rig_queue"]:
            self.products.state(exp_dir(self.data_dir, eid) / "run", "report")

    # -- who -------------------------------------------------------------------------------------

    def login(self, name: str, password: str, client: str) -> tuple[str, str]:
        """(session id, CSRF token) for a right password; Refused (401 / 429) otherwise. Failures
        count per user name and, with ADDRESS_FACTOR times the allowance, per client address."""
        keys = [f"user:{name}"]
        wait = max(self.limiter.locked_for(keys), self.addr_limiter.locked_for([f"addr:{client}"]))
        if wait > 0:
            raise Refused(429, f"too many failed logins for this account or address: try again in {wait:.0f} s")
        u = self.store.user_by_name(name)
        ok = auth.verify_password(password, u["pw_hash"] if u else auth.dummy_hash())
        if not ok or u is None:
            self.limiter.failed(keys)
            self.addr_limiter.failed([f"addr:{client}"])
            raise Refused(401, "wrong user name or password")
        self.limiter.succeeded(f"user:{name}")
        sid, csrf = auth.new_secret(), auth.new_secret()
        self.store.add_session(auth.digest(sid), u["id"], csrf, self.cfg.login.session_ttl_s)
        return sid, csrf

    def session_user(self, sid: str | None) -> Who:
        """The user of session cookie ``sid``; Refused 401 saying why there is none."""
        if not sid:
            raise Refused(401, "not logged in")
        s = self.store.session(auth.digest(sid))
        if s is None:
            raise Refused(401, "this session is not known (logged out, or the account was removed): log in again")
        if s["expires"] < time.time():
            self.store.drop_session(s["id_hash"])
            raise Refused(401, "your session expired: log in again")
        return Who(s, s)

    def token_user(self, token: str) -> Who:
        u = self.store.token_user(auth.digest(token))
        if u is None:
            raise Refused(401, "this API token is not known (`twotank lab token add NAME` makes one)")
        return Who(u)

    @staticmethod
    def check_csrf(who: Who, sent: str | None) -> None:
        """A form's CSRF token must be its session's (API tokens carry no cookie: nothing to forge)."""
        if who.session is None:
            return
        if not sent:
            raise Refused(403, "this form has no CSRF token: reload the page and send it again")
        if not auth.same(sent, who.session["csrf"]):
            raise Refused(403, "this form's CSRF token is not this session's: reload the page and send it again")

    # -- what they may see -------------------------------------------------------------------------

    def visible(self, who: Who, eid: int) -> dict:
        """Experiment ``eid`` if ``who`` may see it; Refused 404 otherwise (another student's
        experiment is as absent as one that does not exist: its id tells nothing)."""
        e = self.store.experiment(eid)
        if e is None or not (who.instructor or e["user_id"] == who.id):
            raise Refused(404, f"no experiment #{eid} of yours")
        return e

    def cancel(self, who: Who, eid: int) -> str:
        e = self.visible(who, eid)
        if e["state"] != "queued":
            raise Refused(409, f"experiment #{eid} is {e['state']}, not queued: only a queued one can be cancelled")
        if not self.store.transition(eid, "cancelled", f"cancelled by {who.name}", expect=["queued"]):
            raise Refused(409, f"experiment #{eid} left the queue meanwhile")
        return f"experiment #{eid} cancelled"

    def abort(self, who: Who, eid: int) -> str:
        e = self.visible(who, eid)
        if e["state"] not in ACTIVE:
            raise Refused(409, f"experiment #{eid} is {e['state']}: only a gating or running one can be aborted")
        if not self.runner.abort(eid, who.name):
            raise Refused(409, f"experiment #{eid} ended meanwhile")
        return f"experiment #{eid}: abort sent"

    # -- a submission ---------------------------------------------------------------------------------

    def quota_check(self, who: Who, res: Resolved, duration_s: float) -> None:
        per_day = self.cfg.quota.experiments_per_day if who.user["experiments_per_day"] is None else who.user["experiments_per_day"]
        minutes = (self.cfg.quota.rig_minutes_per_week if who.user["rig_minutes_per_week"] is None
                   else who.user["rig_minutes_per_week"])
        now = time.time()
        n, _ = self.store.count_since(who.id, now - DAY_S)
        if n >= per_day:
            raise Refused(429, f"quota: {n} experiments in the last 24 h, your quota is {per_day} a day")
        if res.is_rig:
            _, rig_s = self.store.count_since(who.id, now - WEEK_S, rig_only=True)
            if rig_s + duration_s > minutes * 60.0:
                raise Refused(429, f"quota: this {duration_s / 60:.1f} min run would make "
                                   f"{(rig_s + duration_s) / 60:.1f} rig minutes this week, your quota is {minutes:g}")

    def submit(self, who: Who, fields: dict, law: tuple[str, bytes] | None) -> int:
        """Queue an experiment from ``fields`` (Spec's) and an uploaded law (name, bytes): every
        check first (spec, limits, the law check, the experiment loaded, quota), then stored."""
        if law is not None:
            name, data = law
            if len(data) > self.cfg.limits.upload_max_bytes:
                raise Refused(413, f"law file: {len(data)} bytes, larger than this lab's limit of "
                                   f"{self.cfg.limits.upload_max_bytes} bytes")
            if not name.endswith(".py"):
                raise Refused(400, "law file: a Python file (.py) is expected")
            fields = {**fields, "law_file": Path(name.replace("\\", "/")).name, "law": "", "gains": {}}
        try:
            spec = msgspec.convert(fields, Spec)
            res = check_spec(spec, self.cfg, self.targets)
        except (msgspec.ValidationError, SpecError) as e:
            raise Refused(400, f"experiment: {e}") from None
        staged = None
        try:
            if law is not None:
                staged = self._stage_law(law[1], res)
            loaded = load_checked(spec, res, self.cfg, staged)
            duration = float(loaded.scenarios[res.rig].duration_s)
            self.quota_check(who, res, duration)
            eid = self.store.add_experiment(who.id, spec.target, res.is_rig, msgspec.to_builtins(spec), duration)
            if staged is not None:
                d = exp_dir(self.data_dir, eid)
                d.mkdir(parents=True, exist_ok=True)
                staged.rename(d / LAW_FILE)
                staged = None
        except SpecError as e:
            raise Refused(400, f"experiment: {e}") from None
        finally:
            if staged is not None:
                staged.unlink(missing_ok=True)
        self.runner.wake.set()
        return eid

    def _stage_law(self, data: bytes, res: Resolved) -> Path:
        """The upload in the staging directory, checked (:func:`check_law`); Refused if not a law."""
        path = self.data_dir / "staging" / f"{auth.new_secret()[:16]}.py"
        path.write_bytes(data)
        try:
            report = check_law(path)
            why = admissible(report, res.target.kind)
        except Exception:
            path.unlink(missing_ok=True)
            raise
        if why:
            path.unlink(missing_ok=True)
            raise Refused(400, f"law file: {why}")
        return path

    # -- what a page shows -------------------------------------------------------------------------------

    def lane(self, target: str) -> list[str]:
        """The targets whose experiments wait in one queue with ``target``'s: its rig alone, or
        every simulation target (they share the simulation slots)."""
        res = self.targets.get(target)
        if res is None or res.is_rig:
            return [target]
        return [n for n, r in self.targets.items() if not r.is_rig]

    def position(self, e: dict) -> tuple[int, float]:
        """(place in its queue, 1 = next; estimated wait, s) of a queued experiment."""
        lane = self.lane(e["target"])
        n, seconds, rigs = self.store.ahead(lane, e["queue_key"])
        now = time.time()
        wait = sum(max(0.0, queue_estimate_s(r) - (now - (r["started"] or now))) for r in self.store.active(lane))
        wait += queue_estimate_s({"duration_s": seconds, "rig_queue": rigs > 0}, n)  # a lane: all rig runs or none
        if len(lane) > 1 or not self.targets[lane[0]].is_rig:
            wait /= self.cfg.sim_workers
        return n + 1, wait

    def status(self, e: dict, make: bool = False) -> dict:
        """The JSON a page polls: state, its history, queue place and estimate, the gate's verdict
        and whether the report is made (``make``: ask for it now if it is not: the page's view)."""
        out = {"id": e["id"], "state": e["state"], "message": e["message"],
               "transitions": self.store.transitions(e["id"]), "abort_requested": e["abort_requested"]}
        if e["state"] == "queued":
            out["position"], out["wait_s"] = self.position(e)
            out["maintenance"] = self.store.maintenance().get(e["target"])
        if e["verdict"]:
            out["verdict"] = json.loads(e["verdict"])
        run = exp_dir(self.data_dir, e["id"]) / "run"
        if e["state"] in ("completed", "aborted", "failed", "interrupted") and (run / "summary.json").is_file():
            out["report"] = self.products.state(run, "report", make=make)
        return out

    def close(self) -> None:
        self.runner.stop()
        self.hub.close_all()
        self.products.close()
