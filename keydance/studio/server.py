"""The studio's web application (FastAPI): the page, and JSON endpoints that OpenAPI documents
at ``/docs`` (``/openapi.json``).

Every answer to a bad request is a 4xx with one line of JSON, ``{"error": "..."}``, never a
traceback: a ``KeydanceError`` is 400 (or the ``StudioError``'s own status: 403 for a path
outside the folders named on the command line, 404 for an unknown clip, checkpoint or job, 413
for an upload over the cap), a body that does not fit the schema 422. Generation runs in jobs
(a thread pool; one network call at a time), so the page polls for progress and stays
responsive; a page's newer edit cancels its older jobs between segments.
"""

from __future__ import annotations

import json
from importlib.metadata import PackageNotFoundError, version
import logging
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from importlib import resources
from urllib.parse import urlsplit

from fastapi import FastAPI, File, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from keydance.errors import KeydanceError
from keydance.studio.checkpoints import Checkpoints
from keydance.studio.clips import DEFAULT_MAX_UPLOAD, Clips
from keydance.studio.engine import Engine
from keydance.studio.errors import Cancelled, StudioError
from keydance.studio.project import MAX_VARIANTS, Project, parse_project, validation_line

log = logging.getLogger(__name__)

#: The most bodies other than uploads may hold (a project with 64 embedded poses is ~100 kB).
MAX_BODY = 4 * 1024 * 1024
#: Jobs remembered for polling (oldest dropped first), and how long a generate call may wait.
MAX_JOBS = 64
MAX_WAIT_S = 120.0


def _package_version() -> str:
    """The installed keydance's version (the package's own __init__ is the layer above)."""
    try:
        return version("keydance")
    except PackageNotFoundError:
        return "unknown"


def _line(text: str) -> str:
    return " ".join(str(text).split())[:500] or "error"


def error(status: int, message: str, **extra) -> JSONResponse:
    return JSONResponse({"error": _line(message), **extra}, status_code=status)


class BodyTooLarge(Exception):
    pass


class LimitBody:
    """ASGI middleware: a request body over ``limit`` bytes (``upload_limit`` on the upload
    endpoint) is refused with 413 before it is read whole (by its Content-Length, else as it
    streams)."""

    def __init__(self, app, limit: int, upload_limit: int, upload_path: str = "/api/clips/upload"):
        self.app, self.limit, self.upload_limit, self.upload_path = app, limit, upload_limit, upload_path

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.upload_limit if scope.get("path") == self.upload_path else self.limit
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    if int(value) > limit:
                        return await self._refuse(send, limit)
                except ValueError:
                    return await error(400, "bad Content-Length")(scope, receive, send)
        seen = 0
        over = False
        replaced = False

        async def counted():
            nonlocal seen, over
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    over = True
                    raise BodyTooLarge()
            return message

        async def tracked(message):
            # Once the body ran over, whatever the application answers (its parser may call the
            # failure a 400) is replaced by the 413.
            nonlocal replaced
            if over:
                if not replaced:
                    replaced = True
                    await self._refuse(send, limit)
                return
            await send(message)

        try:
            await self.app(scope, counted, tracked)
        except BodyTooLarge:
            if not replaced:
                replaced = True
                await self._refuse(send, limit)

    @staticmethod
    async def _refuse(send, limit: int):
        body = json.dumps({"error": f"request body is over the studio's limit of {limit} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class CheckOrigin:
    """ASGI middleware: refuse a request whose Host is not allowed (DNS rebinding) or that a page
    of another origin sent (its Origin header names another host:port)."""

    def __init__(self, app, allowed_hosts: list[str] | None):
        self.app = app
        self.allowed = None if allowed_hosts is None else {h.lower() for h in allowed_hosts}

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")
        hostname = urlsplit("//" + host).hostname or ""
        if self.allowed is not None and hostname.lower() not in self.allowed:
            return await error(403, f"host {hostname[:60]!r} is not served here")(scope, receive, send)
        origin = headers.get("origin")
        if origin and origin != "null" and urlsplit(origin).netloc.lower() != host.lower():
            return await error(403, "requests from other sites are refused")(scope, receive, send)
        return await self.app(scope, receive, send)


# ----------------------------------------------------------------------------- jobs

class Job:
    def __init__(self, client: str):
        self.id = uuid.uuid4().hex[:16]
        self.client = client
        self.state = "queued"
        self.done = self.total = self.reused = 0
        self.result: bytes | None = None
        self.error: str | None = None
        self.status = 200
        self.cancel = False
        self.finished = threading.Event()
        self.created = time.time()

    def status_json(self) -> bytes:
        head = {"job": self.id, "state": self.state, "done": self.done, "total": self.total, "reused": self.reused}
        if self.error is not None:
            head["error"] = self.error
        text = json.dumps(head)
        if self.result is None:
            return text.encode()
        return text[:-1].encode() + b', "dance": ' + self.result + b"}"


class Jobs:
    def __init__(self, engine: Engine, workers: int = 4):
        self.engine = engine
        self.jobs: OrderedDict[str, Job] = OrderedDict()
        self.lock = threading.Lock()
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="studio-job")

    def submit(self, project: Project, client: str) -> Job:
        job = Job(client)
        with self.lock:
            for other in self.jobs.values():
                if other.client == client and not other.finished.is_set():
                    other.cancel = True
            self.jobs[job.id] = job
            while len(self.jobs) > MAX_JOBS:
                self.jobs.popitem(last=False)
        self.pool.submit(self._run, job, project)
        return job

    def get(self, job_id: str) -> Job:
        with self.lock:
            job = self.jobs.get(job_id)
        if job is None:
            raise StudioError(f"unknown job {job_id[:40]!r}", 404)
        return job

    def _run(self, job: Job, project: Project) -> None:
        def progress(done, total, reused):
            job.done, job.total, job.reused = done, total, reused

        try:
            job.state = "running"
            dance = self.engine.dance(project, progress, lambda: job.cancel)
            job.result = json.dumps(dance.to_json(), separators=(",", ":")).encode()
            job.state = "done"
        except Cancelled:
            job.state, job.error, job.status = "cancelled", "a newer edit replaced this one", 409
        except KeydanceError as err:
            job.state, job.error, job.status = "error", _line(str(err)), getattr(err, "status", 400)
        except Exception as err:  # never a traceback to the page; the log has it
            log.exception("studio job failed")
            job.state, job.error, job.status = "error", _line(f"internal error ({type(err).__name__}: {err})"), 500
        finally:
            job.finished.set()

    def close(self):
        self.pool.shutdown(wait=False, cancel_futures=True)


# ----------------------------------------------------------------------------- the app

class GenerateBody(BaseModel):
    project: Project
    client: str = Field(default="api", max_length=64, description="the page's id: its newer job cancels older ones")


def create_app(clips=(), checkpoints=(), max_upload: int = DEFAULT_MAX_UPLOAD,
               allowed_hosts: list[str] | None = None, workers: int = 4) -> FastAPI:
    """The studio application serving ``clips`` (clip files, melody folders or folders of clips:
    the only places files are read from) with ``checkpoints`` (the first is the default).
    ``allowed_hosts``: the Host names served (None: any; the command line passes the loopback
    names when it binds the loopback)."""
    if not checkpoints:
        from keydance.demo import DEFAULT_CHECKPOINT

        checkpoints = [DEFAULT_CHECKPOINT]
    engine = Engine(Clips(clips, max_upload), Checkpoints(checkpoints))
    jobs = Jobs(engine, workers)
    @asynccontextmanager
    async def lifespan(app):
        yield
        jobs.close()

    app = FastAPI(title="keydance studio", version=_package_version(), lifespan=lifespan,
                  description="Pick key poses, set the controls of each segment and watch the dance. "
                              "Every error is one line of JSON: {\"error\": \"...\"}.")
    app.state.engine = engine
    app.state.jobs = jobs
    _add_error_handlers(app)
    _add_page_and_info(app, engine)
    _add_clip_routes(app, engine)
    _add_generate_routes(app, engine, jobs)
    _add_project_routes(app, engine)
    app.add_middleware(LimitBody, limit=MAX_BODY, upload_limit=max_upload + 256 * 1024)
    app.add_middleware(CheckOrigin, allowed_hosts=allowed_hosts)
    return app


def _add_error_handlers(app: FastAPI) -> None:
    """Every error answered as one line of JSON, ``{"error": "..."}``, never a traceback."""

    @app.exception_handler(KeydanceError)
    async def _keydance_error(request: Request, err: KeydanceError):
        return error(getattr(err, "status", 400), str(err))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, err: RequestValidationError):
        return error(422, validation_line(err.errors()))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, err: StarletteHTTPException):
        return error(err.status_code, str(err.detail))

    @app.exception_handler(Exception)
    async def _internal(request: Request, err: Exception):
        log.exception("studio request failed")
        return error(500, f"internal error ({type(err).__name__})")


def _add_page_and_info(app: FastAPI, engine: Engine) -> None:
    """The page and its files (``static/``), the studio's info, a checkpoint's description."""
    static = resources.files("keydance.studio").joinpath("static")
    app.mount("/static", StaticFiles(directory=str(static)), name="static")

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page():
        return HTMLResponse(static.joinpath("index.html").read_text(encoding="utf-8"))

    @app.get("/api/info", summary="The studio: version, checkpoints, limits")
    def info():
        from keydance.skeleton import PART_NAMES
        from keydance.studio import project as p

        return {"version": _package_version(), "checkpoints": list(engine.checkpoints.entries),
                "default_checkpoint": engine.checkpoints.default, "parts": list(PART_NAMES),
                "roots": list(engine.clips.roots),
                "limits": {"max_upload_bytes": engine.clips.max_upload, "max_keys": p.MAX_KEYS,
                           "max_frames": p.MAX_FRAMES, "max_variants": MAX_VARIANTS, "max_speed": p.MAX_SPEED,
                           "min_length": 5, "max_length": 400, "max_points": p.MAX_POINTS}}

    @app.get("/api/checkpoints/{name}", summary="A checkpoint's skeleton and what it serves (loads it)")
    def checkpoint(name: str):
        return engine.checkpoints.describe(name)


def _add_clip_routes(app: FastAPI, engine: Engine) -> None:
    """The clip list, uploads, and a clip's frames."""

    @app.get("/api/clips", summary="The clips: those named on the command line (read on first use) and uploads")
    def clip_list():
        return {"clips": engine.clips.list()}

    @app.post("/api/clips/upload", summary="Upload a clip: .bvh, .npz, or a .zip of a melody folder")
    async def upload(file: UploadFile = File(...)):
        cap = engine.clips.max_upload
        data = await file.read(cap + 1)
        if len(data) > cap:
            raise StudioError(f"upload is over the studio's limit of {cap} bytes", 413)
        entry = await _in_thread(engine.clips.add_upload, file.filename or "clip", data)
        return {"id": entry.id, "name": entry.name, "frames": int(entry.motion.num_frames),
                "fps": float(entry.motion.fps)}

    @app.get("/api/clips/{clip_id:path}",
             summary="A clip's frames (cm, the checkpoint skeleton's joint order, flattened per frame)")
    def clip(clip_id: str, checkpoint: str | None = Query(default=None, max_length=200)):
        payload = engine.clip_payload(clip_id, checkpoint or engine.checkpoints.default)
        return Response(json.dumps(payload, separators=(",", ":")), media_type="application/json")


def _add_generate_routes(app: FastAPI, engine: Engine, jobs: Jobs) -> None:
    """Generation jobs (started, polled) and the export of a project's dance."""

    @app.post("/api/generate", summary="Generate a project's dance: a job, its dance when done",
              description="Answers once the job is done or `wait` seconds have passed, with the job's state "
                          "and progress (`done` of `total` segments, `reused` from the cache) and, when done, "
                          "`dance`: frames, fps, key_frames, candidates (per candidate, per frame the flat "
                          "joint positions, cm), trajectory, target_factors, generated_factors, segments.")
    def generate(body: GenerateBody, wait: float = Query(default=0.0, ge=0.0, le=MAX_WAIT_S)):
        engine.plan(body.project)  # a bad project is answered now, not by the job
        job = jobs.submit(body.project, body.client)
        if wait > 0:
            job.finished.wait(wait)
        if job.finished.is_set() and job.state in ("error", "cancelled"):
            return error(job.status, job.error or "failed", job=job.id, state=job.state)
        return Response(job.status_json(), media_type="application/json")

    @app.get("/api/jobs/{job_id}", summary="A job's state and progress, and its dance when done")
    def job_status(job_id: str):
        return Response(jobs.get(job_id).status_json(), media_type="application/json")

    @app.post("/api/export", summary="The project's dance (the picked variant) as a .bvh, .npz or .json download")
    def export(project: Project, format: str = Query(default="bvh", pattern="^(bvh|npz|json)$")):
        data, name = engine.export(project, format)
        media = {"bvh": "text/plain", "npz": "application/octet-stream", "json": "application/json"}[format]
        return Response(data, media_type=media, headers={"Content-Disposition": f'attachment; filename="{name}"'})


def _add_project_routes(app: FastAPI, engine: Engine) -> None:
    """A project file checked (and normalised)."""

    @app.post("/api/project/validate", summary="Check a project file: the project, normalised, or one line why not",
              openapi_extra={"requestBody": {"content": {"application/json": {"schema": {"type": "object"}}},
                                             "required": True}})
    async def validate(request: Request):
        raw = await request.body()
        try:
            doc = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise StudioError("project file is not UTF-8 text") from None
        except json.JSONDecodeError as err:
            raise StudioError(f"project file is not valid JSON ({err.msg}, line {err.lineno})") from None
        except RecursionError:
            raise StudioError("project file is nested too deeply") from None
        project = parse_project(doc)
        if project.checkpoint not in engine.checkpoints.entries:
            raise StudioError(f"unknown checkpoint {project.checkpoint[:80]!r}; this studio has "
                              f"{', '.join(engine.checkpoints.entries)}", 404)
        return project.model_dump()


async def _in_thread(fn, *args):
    from starlette.concurrency import run_in_threadpool

    return await run_in_threadpool(fn, *args)
