"""The lab service's pages and API (Starlette): login, the experiments (a form to submit one, the
list, the queue), an experiment's page (state, queue place, live plot by server-sent events,
metrics, figures, manifest, downloads), the instructor's page (quotas, maintenance, the queue's
order), API tokens, and ``/api/`` for ``twotank lab submit``.

Every form carries its session's CSRF token (the login form a double-submit cookie's); cookies are
HttpOnly and SameSite=Lax (Secure with ``login.cookie_secure``); every page gets a strict
Content-Security-Policy (scripts and styles from /static only). A refused request is answered with
its reason (HTML for a page, JSON for /api and the page's own polls) and stores nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
from pathlib import Path
from urllib.parse import quote

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.templating import Jinja2Templates

from agents.apps.lab import auth, pages
from agents.apps.lab.runner import exp_dir
from agents.apps.lab.service import Lab, Refused, Who

COOKIE, LOGIN_COOKIE = "twotank_lab", "twotank_lab_login"
HERE = Path(__file__).parent
TEMPLATES = Jinja2Templates(directory=HERE / "templates")
FORM_OVERHEAD_B = 64 * 1024  #: a submission's fields beside its law file, bytes at most
LIVE_PERIOD_S = 0.25  #: the live plot's update period, s
#: Files of a run a page offers (its directory holds only what twotank run / report / export wrote).
FILE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,120}$")
FILE_SUFFIXES = (".rrd", ".mcap", ".json", ".jsonl", ".npz", ".md", ".svg", ".png", ".pdf", ".csv", ".zip", ".py")
HEADERS = [(b"content-security-policy", b"default-src 'self'; img-src 'self' data:; object-src 'none'; "
                                        b"frame-ancestors 'none'; base-uri 'none'; form-action 'self'"),
           (b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"),
           (b"referrer-policy", b"same-origin"), (b"cache-control", b"no-store")]
#: The script and the style sheet: kept by the browser for an hour (every page names them).
STATIC_HEADERS = HEADERS[:-1] + [(b"cache-control", b"public, max-age=3600")]


def lab_of(request: Request) -> Lab:
    return request.app.state.lab


def wants_json(request: Request) -> bool:
    p = request.url.path
    return p.startswith("/api/") or p.endswith(".json") or p.endswith("/live") or \
        "application/json" in request.headers.get("accept", "")


def who_of(request: Request) -> Who:
    """The user of this request (API token or session cookie); Refused 401 otherwise."""
    lab = lab_of(request)
    authz = request.headers.get("authorization", "")
    if authz.lower().startswith("bearer "):
        return lab.token_user(authz[7:].strip())
    return lab.session_user(request.cookies.get(COOKIE))


async def form_of(request: Request, who: Who, max_bytes: int = FORM_OVERHEAD_B):
    """The request's form, its size checked before it is read, its CSRF token checked."""
    n = request.headers.get("content-length")
    if n is None or not n.isdigit():
        raise Refused(411, "a form needs its Content-Length")
    if int(n) > max_bytes:
        raise Refused(413, f"the request is {int(n)} bytes, larger than this lab's limit of {max_bytes} bytes")
    form = await request.form(max_files=1, max_fields=40, max_part_size=FORM_OVERHEAD_B)
    lab_of(request).check_csrf(who, form.get("csrf") or request.headers.get("x-csrf-token"))
    return form


def page(request: Request, name: str, who: Who | None, http_status: int = 200, **ctx) -> Response:
    return TEMPLATES.TemplateResponse(request, name, {"who": who, "lab": lab_of(request), **ctx},
                                      status_code=http_status)


async def on_refused(request: Request, exc: Refused) -> Response:
    if wants_json(request):
        return JSONResponse({"error": exc.message}, status_code=exc.status)
    if exc.status == 401 and request.method == "GET":
        return RedirectResponse(f"/login?why={quote(exc.message)}", status_code=303)
    return page(request, "error.html", None, http_status=exc.status, message=exc.message, code=exc.status)


async def on_not_found(request: Request, exc) -> Response:
    code = getattr(exc, "status_code", 404)
    msg = getattr(exc, "detail", "") or "not found"
    if wants_json(request):
        return JSONResponse({"error": msg}, status_code=code)
    return page(request, "error.html", None, http_status=code, message=msg, code=code)


# -- login ---------------------------------------------------------------------------------------


async def login_page(request: Request) -> Response:
    token = request.cookies.get(LOGIN_COOKIE) or auth.new_secret()
    resp = page(request, "login.html", None, csrf=token, why=request.query_params.get("why", "")[:200])
    _cookie(request, resp, LOGIN_COOKIE, token, max_age=3600)
    return resp


def _cookie(request: Request, resp: Response, name: str, value: str, max_age: int | None = None) -> None:
    resp.set_cookie(name, value, max_age=max_age, httponly=True, samesite="lax", path="/",
                    secure=lab_of(request).cfg.login.cookie_secure)


async def login_post(request: Request) -> Response:
    lab = lab_of(request)
    form = await request.form(max_files=0, max_fields=10, max_part_size=4096)
    sent, want = form.get("csrf"), request.cookies.get(LOGIN_COOKIE)
    if not sent or not auth.same(sent, want):
        raise Refused(403, "the login form's CSRF token is missing or not this browser's: reload the login page")
    client = request.client.host if request.client else "?"
    try:
        sid, _ = lab.login(str(form.get("name", ""))[:100], str(form.get("password", ""))[:1000], client)
    except Refused as e:
        return page(request, "login.html", None, http_status=e.status, csrf=want, why=e.message)
    resp = RedirectResponse("/experiments", status_code=303)
    _cookie(request, resp, COOKIE, sid, max_age=int(lab.cfg.login.session_ttl_s))
    resp.delete_cookie(LOGIN_COOKIE, path="/")
    return resp


async def logout(request: Request) -> Response:
    who = who_of(request)
    await form_of(request, who)
    lab_of(request).store.drop_session(who.session["id_hash"])
    resp = RedirectResponse("/login?why=logged%20out", status_code=303)
    resp.delete_cookie(COOKIE, path="/")
    return resp


async def home(request: Request) -> Response:
    return RedirectResponse("/experiments", status_code=303)


# -- experiments ---------------------------------------------------------------------------------


async def experiments_page(request: Request) -> Response:
    who = who_of(request)
    return page(request, "experiments.html", who, **pages.experiments(lab_of(request), who))


async def submit_form(request: Request) -> Response:
    lab, who = lab_of(request), who_of(request)
    form = await form_of(request, who, lab.cfg.limits.upload_max_bytes + FORM_OVERHEAD_B)
    law = None
    up = form.get("law_file")
    if up is not None and not isinstance(up, str) and up.filename:
        data = await up.read(lab.cfg.limits.upload_max_bytes + 1)
        law = (up.filename, data)
    fields = pages.fields_of_form(form)
    eid = await asyncio.to_thread(lab.submit, who, fields, law)  # the law check and the loader: off the loop
    return RedirectResponse(f"/experiments/{eid}", status_code=303)


async def experiment_page(request: Request) -> Response:
    lab, who = lab_of(request), who_of(request)
    e = lab.visible(who, request.path_params["eid"])
    return page(request, "experiment.html", who, **pages.experiment(lab, who, e))


async def status_json(request: Request) -> Response:
    lab, who = lab_of(request), who_of(request)
    return JSONResponse(lab.status(lab.visible(who, request.path_params["eid"])))


async def live(request: Request) -> Response:
    """Server-sent events of a running experiment: ``data:`` the new samples (t, h1, h2, r, u),
    the law's internals and the last events, 4 times a second; ``event: end`` when it ended."""
    lab, who = lab_of(request), who_of(request)
    e = lab.visible(who, request.path_params["eid"])
    if e["state"] != "running" or not e["endpoint"]:
        raise Refused(409, f"experiment #{e['id']} is {e['state']}: there is no live view")
    res = lab.targets[e["target"]]
    try:
        feed = await asyncio.to_thread(lab.hub.open, e["id"], e["endpoint"], res.loaded.deploy.zenoh, res.rig)
    except Exception as ex:  # noqa: BLE001 (its router not up yet, or gone: the page retries)
        raise Refused(503, f"the live view of experiment #{e['id']} is not reachable yet ({type(ex).__name__})") from None
    start = request.query_params.get("from", "0")
    start = int(start) if start.isdigit() else 0
    return StreamingResponse(_events(request, lab, e["id"], feed, start), media_type="text/event-stream",
                             headers={"x-accel-buffering": "no"})


async def _events(request: Request, lab: Lab, eid: int, feed, i: int):
    yield "retry: 2000\n\n"
    quiet = 0
    while True:
        feed.drain()
        if i < len(feed.t):
            yield f"data: {json.dumps(feed.since(i), default=str)}\n\n"
            i, quiet = len(feed.t), 0
        elif (quiet := quiet + 1) % 8 == 0:
            yield ": waiting for samples\n\n"
        state = lab.store.experiment(eid)["state"]
        if state != "running":
            yield f"event: end\ndata: {json.dumps({'state': state})}\n\n"
            return
        if await request.is_disconnected():
            return
        await asyncio.sleep(LIVE_PERIOD_S)


async def cancel(request: Request) -> Response:
    return await _act(request, lambda lab, who, eid: lab.cancel(who, eid))


async def abort(request: Request) -> Response:
    return await _act(request, lambda lab, who, eid: lab.abort(who, eid))


async def move(request: Request) -> Response:
    def do(lab, who, eid):
        if not who.instructor:
            raise Refused(403, "only an instructor reorders the queue")
        lab.visible(who, eid)
        if not lab.store.move(eid, to_front=request.query_params.get("to", "front") == "front"):
            raise Refused(409, f"experiment #{eid} is not queued")
        return f"experiment #{eid} moved"
    return await _act(request, do)


async def _act(request: Request, do) -> Response:
    lab, who = lab_of(request), who_of(request)
    await form_of(request, who)
    eid = request.path_params["eid"]
    msg = do(lab, who, eid)
    if wants_json(request) or who.session is None:
        return JSONResponse({"ok": True, "message": msg})
    return RedirectResponse(f"/experiments/{eid}", status_code=303)


async def download(request: Request) -> Response:
    lab, who = lab_of(request), who_of(request)
    e = lab.visible(who, request.path_params["eid"])
    name = request.path_params["name"]
    if not FILE_NAME.match(name) or ".." in name or not name.endswith(FILE_SUFFIXES):
        raise Refused(400, f"file name {name[:80]!r}: not a file of an experiment")
    d = exp_dir(lab.data_dir, e["id"])
    run = (d / "run").resolve()
    if name == "csv.zip":
        state = lab.products.state(run, "csv")
        if state != "ready":
            raise Refused(202 if state == "pending" else 500, f"the CSV files are {state}: reload in a few seconds")
    path = (d / name if name == "law.py" else run / name).resolve()
    if not path.is_file() or not path.is_relative_to(d.resolve()):
        raise Refused(404, f"experiment #{e['id']} has no file {name!r}")
    inline = name.endswith((".svg", ".png"))
    return FileResponse(path, filename=None if inline else name,
                        media_type="image/svg+xml" if name.endswith(".svg") else None)


# -- instructor, tokens, API -----------------------------------------------------------------------


async def admin_page(request: Request) -> Response:
    who = who_of(request)
    if not who.instructor:
        raise Refused(403, "the instructor's page")
    return page(request, "admin.html", who, **pages.admin(lab_of(request), who))


async def admin_post(request: Request) -> Response:
    lab, who = lab_of(request), who_of(request)
    if not who.instructor:
        raise Refused(403, "only an instructor sets quotas and maintenance")
    form = await form_of(request, who)
    pages.admin_action(lab, request.path_params["what"], form)
    return RedirectResponse("/admin", status_code=303)


async def tokens_page(request: Request) -> Response:
    lab, who = lab_of(request), who_of(request)
    new = None
    if request.method == "POST":
        form = await form_of(request, who)
        new = auth.new_secret()
        lab.store.add_token(auth.digest(new), who.id, str(form.get("label", ""))[:80] or "script")
    return page(request, "tokens.html", who, new_token=new)


async def api_experiments(request: Request) -> Response:
    lab, who = lab_of(request), who_of(request)
    if request.method == "GET":
        return JSONResponse([pages.brief(e) for e in lab.store.experiments(None if who.instructor else who.id)])
    n = request.headers.get("content-length")
    limit = 2 * lab.cfg.limits.upload_max_bytes + FORM_OVERHEAD_B  # the law's text in JSON: escapes
    if n is None or not n.isdigit() or int(n) > limit:
        raise Refused(413, f"the request must give its Content-Length, at most {limit} bytes")
    lab.check_csrf(who, request.headers.get("x-csrf-token"))
    try:
        body = json.loads(await request.body())
    except ValueError as e:
        raise Refused(400, f"the body is not JSON: {e}") from None
    if not isinstance(body, dict):
        raise Refused(400, "the body is a JSON object of the experiment's fields")
    law = body.pop("law_source", None)
    law_t = (str(body.get("law_file") or "law.py"), law.encode()) if isinstance(law, str) else None
    eid = await asyncio.to_thread(lab.submit, who, body, law_t)
    return JSONResponse({"id": eid, "url": f"/experiments/{eid}"}, status_code=201)


async def api_experiment(request: Request) -> Response:
    lab, who = lab_of(request), who_of(request)
    return JSONResponse(lab.status(lab.visible(who, request.path_params["eid"])))


class SecurityHeaders:
    """Pure ASGI middleware (streamed responses pass through untouched): the headers of :data:`HEADERS`."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        headers = HEADERS if not scope["path"].startswith("/static/") else STATIC_HEADERS

        async def send_with(msg):
            if msg["type"] == "http.response.start":
                msg["headers"] = list(msg.get("headers", [])) + headers
            await send(msg)
        return await self.app(scope, receive, send_with)


def create_app(lab: Lab) -> Starlette:
    """The ASGI application of ``lab``; its dispatcher starts and stops with the app (lifespan)."""
    eid = "/experiments/{eid:int}"
    routes = [
        Route("/", home), Route("/login", login_page, methods=["GET"]), Route("/login", login_post, methods=["POST"]),
        Route("/logout", logout, methods=["POST"]),
        Route("/experiments", experiments_page, methods=["GET"]), Route("/experiments", submit_form, methods=["POST"]),
        Route(eid, experiment_page), Route(eid + "/status.json", status_json), Route(eid + "/live", live),
        Route(eid + "/cancel", cancel, methods=["POST"]), Route(eid + "/abort", abort, methods=["POST"]),
        Route(eid + "/move", move, methods=["POST"]), Route(eid + "/files/{name:str}", download),
        Route("/admin", admin_page), Route("/admin/{what:str}", admin_post, methods=["POST"]),
        Route("/tokens", tokens_page, methods=["GET", "POST"]),
        Route("/api/experiments", api_experiments, methods=["GET", "POST"]),
        Route("/api/experiments/{eid:int}", api_experiment),
        Route("/api/experiments/{eid:int}/cancel", cancel, methods=["POST"]),
        Route("/api/experiments/{eid:int}/abort", abort, methods=["POST"]),
        Mount("/static", StaticFiles(directory=HERE / "static"), name="static"),
    ]

    @contextlib.asynccontextmanager
    async def lifespan(app):
        lab.runner.start()
        try:
            yield
        finally:
            await asyncio.to_thread(lab.close)

    app = Starlette(routes=routes, lifespan=lifespan,
                    exception_handlers={Refused: on_refused, 404: on_not_found, 405: on_not_found})
    app.state.lab = lab
    return SecurityHeaders(app)
