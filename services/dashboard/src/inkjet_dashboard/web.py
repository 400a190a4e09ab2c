"""The dashboard's HTTPS application: a page, its JSON, its pictures and an event stream.

Every request is from a browser that showed a client certificate of the cluster's CA (the
TLS layer refuses anyone else); its common name is the user, the same name the CLI's
certificate carries. Every answer is asked of the coordinator under that name, so a user
sees and cancels only their own jobs, and ``admin`` all of them.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import re
import statistics
import time
import zipfile
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from importlib import resources
from pathlib import PurePosixPath
from typing import Any

import yaml
from aiohttp import web
from inkjet.calibration.check import MISMATCH
from inkjet.config import parse_job
from inkjet.runtime.client import NoCoordinator, Refused
from inkjet.runtime.keys import ADMIN
from inkjet.runtime.messages import NAME_PATTERN, TERMINAL, Action, JobStatus
from inkjet.runtime.roles import SERVICES

from inkjet_dashboard import render
from inkjet_dashboard.feed import Feed, JobProgress

log = logging.getLogger("inkjet.dashboard")
USER = web.RequestKey("user", str)
FEED = web.AppKey("feed", Feed)
PREVIEWS = web.AppKey("previews", dict)
LOCKS = web.AppKey("locks", dict)
FINISHED = web.AppKey("finished", dict)  # job → layers done, for jobs that ended unseen
SETTINGS = web.AppKey("settings", dict)  # job → what sets its layers' time (settings_of)
JOB = "job.yaml"
LAYERS = web.AppKey("layers", OrderedDict)  # (job, controller, layer) → LayerMaps, newest last
LAYERS_KEPT = 32
"""Stored layers whose drawn maps are kept (about 0.5 MB each): a stored layer never
changes, so going back and forth in the layer picker asks the coordinator once a layer."""
MAPS = tuple(render.MAP_STYLES)
PICTURES = (*MAPS, "errors", "convergence", "bed")
HEARTBEAT_SECONDS = 15.0
CANCEL_HEADER = "X-Inkjet-Dashboard"
"""A header every cancel must carry: a page of another site cannot send it without this
server's consent (CORS), so a forged form post is refused even with the browser's
certificate."""
STATIC = {"app.js": "text/javascript", "style.css": "text/css"}
SITES = (None, "same-origin", "none")
"""The ``Sec-Fetch-Site`` a request may carry (none: typed, or a bookmark; no header: not a
browser's fetch, or an old browser): another site's page cannot make the browser ask this
server anything but the page itself, nor tell from a picture's loading whether a job is
the user's."""
FILE_TYPES = {".png": "image/png", ".json": "application/json", ".yaml": "application/yaml"}
"""Content types of a result's files by suffix; any other is served as bytes (layer files)."""
ZIP_BATCH_BYTES = 32 * 2**20
"""A zip of a result is asked of the coordinator in parts of about this size (a file larger
than this alone), so the dashboard holds only one part of it at a time."""


@dataclass
class Preview:
    """One job's page as last drawn, and what it was drawn from."""

    owner: str
    version: tuple[int, JobStatus, int] | None  # layers done, status, worker changes
    data: dict[str, Any]
    pictures: dict[str, bytes]


@dataclass(frozen=True)
class LayerMaps:
    """One stored layer's maps as drawn for the layer picker: its owner's, and the admin's."""

    owner: str
    data: dict[str, Any]
    pictures: dict[str, bytes]


def user_of(request: web.Request) -> str:
    """The common name of the browser's client certificate; 403 for a service's."""
    certificate = request.transport.get_extra_info("peercert") if request.transport else None
    names = [
        v for rdn in (certificate or {}).get("subject", ()) for k, v in rdn if k == "commonName"
    ]
    if len(names) != 1 or names[0] in SERVICES:
        raise web.HTTPForbidden(text="a user's client certificate of this cluster is required")
    return names[0]


@web.middleware
async def identify(request: web.Request, handler: Any) -> web.StreamResponse:
    request[USER] = user_of(request)
    if request.path != "/" and request.headers.get("Sec-Fetch-Site") not in SITES:
        raise web.HTTPForbidden(text="asked from another site's page: open the dashboard itself")
    response = await handler(request)
    response.headers.setdefault("Cache-Control", "no-store")
    response.headers["Content-Security-Policy"] = "default-src 'self'; img-src 'self'"
    response.headers["X-Content-Type-Options"] = "nosniff"
    return response


def job_id_of(request: web.Request) -> str:
    job_id = request.match_info["job"]
    if not re.match(NAME_PATTERN, job_id):
        raise web.HTTPNotFound(text=f"no job {job_id!r}")
    return job_id


async def asked(
    feed: Feed, user: str, action: Action, job_id: str | None = None, **fields: Any
) -> tuple[dict[str, Any], dict[str, Any]]:
    """An API call for ``user``, its data and arrays; the coordinator's refusal is a 403
    (another's job), a 404 (no such job, layer or file) or a 409, its absence a 503."""
    try:
        return await feed.call(user, action, job_id, **fields)
    except Refused as refusal:
        reason = str(refusal)
        status = (
            web.HTTPForbidden
            if "not yours" in reason
            else web.HTTPNotFound
            if reason.startswith("no ")
            else web.HTTPConflict
        )
        raise status(text=reason) from None
    except NoCoordinator as err:
        raise web.HTTPServiceUnavailable(text=str(err)) from None


async def index(request: web.Request) -> web.Response:
    page = resources.files("inkjet_dashboard").joinpath("static/index.html").read_text()
    return web.Response(text=page, content_type="text/html")


async def static(request: web.Request) -> web.Response:
    name = request.match_info["name"]
    if name not in STATIC:
        raise web.HTTPNotFound()
    body = resources.files("inkjet_dashboard").joinpath(f"static/{name}").read_text()
    return web.Response(text=body, content_type=STATIC[name])


async def no_icon(request: web.Request) -> web.Response:
    return web.Response(status=204)


async def me(request: web.Request) -> web.Response:
    return web.json_response({"user": request[USER], "admin": request[USER] == ADMIN})


async def jobs(request: web.Request) -> web.Response:
    """The user's jobs with owner, state, times, layers done, the newest layer's time, the
    running job's :func:`eta` and the queued ones' (:func:`queue_etas`); and the workers
    lost lately (``lost``: worker, epoch seconds), which every user's page alerts."""
    feed = request.app[FEED]
    listed = (await asked(feed, request[USER], "jobs"))[0]["jobs"]
    for job in listed:
        seen = feed.progress.get(job["id"])
        layers = seen.layers if seen else {}
        job["layers_total"] = job["layers"] * len(job["controllers"])
        job["layers_done"] = seen.latest.layers_done if seen else await unseen_layers(request, job)
        job["layers_by_controller"] = by_controller(job["layers_done"], job)
        job["last_seconds"] = layers[max(layers)]["seconds"] if layers else None
        job["message"] = seen.latest.message if seen else job["reason"]
        job["eta"] = eta(job, seen)
    await queue_etas(request, listed)
    return web.json_response({"jobs": listed, "lost": list(feed.lost)})


def by_controller(done: int, job: dict[str, Any]) -> dict[str, int]:
    """Layers done per controller: they print one after the other, each all its layers."""
    layers = job["layers"]
    return {c: min(max(done - i * layers, 0), layers) for i, c in enumerate(job["controllers"])}


def arrivals(job: dict[str, Any], seen: JobProgress) -> dict[int, float]:
    """When each count of the job's layers done was first published (epoch seconds), and
    0 at the job's start."""
    arrived = dict(seen.arrived)
    if job["started"] is not None:
        arrived[0] = datetime.fromisoformat(job["started"]).timestamp()
    return arrived


def walls(arrived: dict[int, float], counts: range) -> list[float]:
    """The wall times of the layers that brought the layers done to each of ``counts``,
    between their progress messages (those seen)."""
    return [arrived[k] - arrived[k - 1] for k in counts if k in arrived and k - 1 in arrived]


def eta(job: dict[str, Any], seen: JobProgress | None) -> dict[str, Any] | None:
    """When a running job should end (``at``, epoch seconds): the median wall time of the
    layers of the controller printing now (``layer_seconds``, between their progress
    messages, the first layer from the job's start) times the layers left. ``lower_bound``
    while open loop prints before DMPC, whose layers also plan and so take longer. None
    until a layer of the controller printing now has been timed."""
    if job["status"] != "running" or seen is None:
        return None
    layers, done, controllers = job["layers"], job["layers_done"], job["controllers"]
    arrived = arrivals(job, seen)
    current = min(done // layers, len(controllers) - 1)
    timed = walls(arrived, range(current * layers + 1, done + 1))
    if not timed or done not in arrived:
        return None
    per_layer = statistics.median(timed)
    return {
        "at": arrived[done] + per_layer * (job["layers_total"] - done),
        "layer_seconds": per_layer,
        "lower_bound": current < len(controllers) - 1,
    }


async def queue_etas(request: web.Request, listed: list[dict[str, Any]]) -> None:
    """The listed queued jobs' ETAs, one after the other from the running job's: each
    job's layers times the median layer wall time of each of its controllers (``per_layer``)
    over the listed jobs with its settings (:func:`settings_of`) that this dashboard saw
    print; ``starts`` when the job before it ends. ``lower_bound`` when the running job's
    is, or a job the user cannot see lies between in the queue (a ``seq`` not listed: it
    waits there, or was cancelled). None from the first job whose settings were never timed
    on, and for all while the running job is not the user's or has no ETA yet."""
    running = [job for job in listed if job["status"] == "running"]
    queued = sorted((job for job in listed if job["status"] == "queued"), key=lambda j: j["seq"])
    if len(running) != 1 or running[0]["eta"] is None or not queued:
        return
    medians = await layer_medians(request, listed)
    listed_seqs = {job["seq"] for job in listed}
    ahead, at, bound = running[0], running[0]["eta"]["at"], running[0]["eta"]["lower_bound"]
    for job in queued:
        settings = await settings_of(request, job["id"])
        per_layer = {c: medians.get((settings, c)) for c in job["controllers"]}
        if None in per_layer.values():
            return
        bound = bound or not set(range(ahead["seq"] + 1, job["seq"])) <= listed_seqs
        starts, at = at, at + job["layers"] * sum(per_layer.values())  # type: ignore[arg-type]
        job["eta"] = {"at": at, "starts": starts, "per_layer": per_layer, "lower_bound": bound}
        ahead = job


async def layer_medians(
    request: web.Request, listed: list[dict[str, Any]]
) -> dict[tuple[str, str], float]:
    """The median layer wall time by (settings, controller) over the listed jobs whose
    layers this dashboard saw printed."""
    feed = request.app[FEED]
    timed: dict[tuple[str, str], list[float]] = {}
    for job in listed:
        seen = feed.progress.get(job["id"])
        if seen is None or job["status"] == "queued":
            continue
        arrived, layers = arrivals(job, seen), job["layers"]
        for index, controller in enumerate(job["controllers"]):
            found = walls(arrived, range(index * layers + 1, (index + 1) * layers + 1))
            if found:
                key = (await settings_of(request, job["id"]), controller)
                timed.setdefault(key, []).extend(found)
    return {key: statistics.median(found) for key, found in timed.items()}


async def settings_of(request: web.Request, job_id: str) -> str:
    """What sets how long a job's layers take: its document (from its result's
    ``job.yaml``, for this user) but for its name, seed, layer count and whether it also
    prints open loop, as canonical JSON. Fetched once a job: a job's document never changes."""
    known: dict[str, str] = request.app[SETTINGS]
    if job_id not in known:
        arrays = (await asked(request.app[FEED], request[USER], "result", job_id, paths=[JOB]))[1]
        document = parse_job(yaml.safe_load(arrays[JOB].tobytes())).model_dump(mode="json")
        for name in ("name", "seed", "compare_open_loop"):
            del document[name]
        del document["part"]["layers"]
        known[job_id] = json.dumps(document, sort_keys=True)
    return known[job_id]


async def unseen_layers(request: web.Request, job: dict[str, Any]) -> int:
    """Layers done of a job whose progress the dashboard has not seen (it ended, or began,
    before the dashboard started): asked of the coordinator, and remembered once it ended."""
    finished: dict[str, int] = request.app[FINISHED]
    if job["status"] == "queued":
        return 0
    if job["id"] not in finished:
        done = sum(
            (await asked(request.app[FEED], request[USER], "status", job["id"]))[0][
                "layers_done"
            ].values()
        )
        if job["status"] not in TERMINAL:
            return done
        finished[job["id"]] = done
    return finished[job["id"]]


async def preview_of(request: web.Request, job_id: str, fresh: bool) -> Preview:
    """The job's page for this user. ``fresh``: drawn again if something was published
    since (the page's JSON asks so); otherwise the last drawing (its pictures, asked right
    after the JSON, match it or are newer)."""
    feed, user = request.app[FEED], request[USER]
    previews: dict[str, Preview] = request.app[PREVIEWS]
    locks: dict[str, asyncio.Lock] = request.app[LOCKS]
    async with locks.setdefault(job_id, asyncio.Lock()):  # one drawing of a job at a time
        seen = feed.progress.get(job_id)
        version = (
            (seen.latest.layers_done, seen.latest.status, feed.workers_changed) if seen else None
        )
        cached = previews.get(job_id)
        mine = cached if cached is not None and user in (cached.owner, ADMIN) else None
        if mine is not None and (not fresh or mine.version == version):
            return mine
        began = time.perf_counter()
        data, arrays = await asked(feed, user, "preview", job_id)
        asked_at = time.perf_counter()
        workers = (await asked(feed, user, "workers"))[0]
        holders = {}
        if workers["job"] == job_id:
            holders = {r: w for w, regions in workers["workers"].items() for r in regions}
        layers = seen.layers if seen else {}
        changes = {done: layer["price_changes"] for done, layer in layers.items()}
        drawing = time.perf_counter()
        pictures, scales = await asyncio.to_thread(draw, data, arrays, holders, changes)
        log.debug(
            "job %s for %s: preview %.3f s, workers %.3f s, drawn in %.3f s",
            job_id,
            user,
            asked_at - began,
            drawing - asked_at,
            time.perf_counter() - drawing,
        )
        data |= {
            "history": against_open_loop(data["history"]),
            "scales": scales,
            "holders": holders,
            "price_changes": changes,
            "pictures": sorted(pictures),
            "model_mismatch": MISMATCH,
        }
        preview = Preview(data["job"]["owner"], version, data, pictures)
        previews[job_id] = preview
        return preview


def against_open_loop(history: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``history`` with, on each layer of a job that also printed it open loop, open loop's
    error figures of the same layer and DMPC's RMS error as a share of open loop's
    (``rms_to_open_loop``: 0.4 is 60 % better). Both printed the same reference on the same
    printer (one seed), so the layers compare one to one."""
    open_loop = {h["layer"]: h for h in history if h["controller"] == "ol"}
    compared = []
    for layer in history:
        ol = open_loop.get(layer["layer"])
        if layer["controller"] != "ol" and ol is not None:
            layer = layer | {
                "open_loop_rms_error_mm": ol["rms_error_mm"],
                "open_loop_max_abs_error_mm": ol["max_abs_error_mm"],
                "rms_to_open_loop": layer["rms_error_mm"] / ol["rms_error_mm"]
                if ol["rms_error_mm"] > 0
                else None,
            }
        compared.append(layer)
    return compared


def draw(
    data: dict[str, Any],
    arrays: dict[str, Any],
    holders: dict[int, str],
    changes: dict[int, list[float]],
) -> tuple[dict[str, bytes], dict[str, dict[str, Any]]]:
    """Every picture of a job's page (maps and errors only once a layer is stored), and each
    map's colour scale as the page states it."""
    pictures, scales = draw_maps(arrays)
    if data["history"]:
        pictures["errors"] = render.errors_png(data["history"])
    pictures["convergence"] = render.convergence_png(data["history"], changes)
    pictures["bed"] = render.bed_png(data["grid"], data["regions"], holders)
    return pictures, scales


def draw_maps(arrays: dict[str, Any]) -> tuple[dict[str, bytes], dict[str, dict[str, Any]]]:
    """The maps a preview carried, each with its colour bar, and their scales as stated."""
    scales = {name: render.Scale.of(name, arrays[name]) for name in MAPS if name in arrays}
    pictures = {name: render.map_png(arrays[name], scale) for name, scale in scales.items()}
    return pictures, {name: scale.shown() for name, scale in scales.items()}


async def layer_maps_of(request: web.Request) -> LayerMaps:
    """A stored layer's maps for this user, drawn once and kept (:data:`LAYERS_KEPT`): the
    coordinator sends an earlier layer's from its layer file. The newest layer's page
    (:func:`preview_of`) is left as it is, so the live view goes on beside a picked layer."""
    feed, user, job_id = request.app[FEED], request[USER], job_id_of(request)
    controller, layer = request.match_info["controller"], int(request.match_info["layer"])
    if not re.match(NAME_PATTERN, controller):
        raise web.HTTPNotFound(text=f"no controller {controller!r}")
    kept: OrderedDict[tuple[str, str, int], LayerMaps] = request.app[LAYERS]
    key = (job_id, controller, layer)
    async with request.app[LOCKS].setdefault(job_id, asyncio.Lock()):
        cached = kept.get(key)
        if cached is None or user not in (cached.owner, ADMIN):
            data, arrays = await asked(
                feed, user, "preview", job_id, controller=controller, layer=layer
            )
            pictures, scales = await asyncio.to_thread(draw_maps, arrays)
            shown = {"controller": controller, "layer": layer, "scales": scales}
            cached = LayerMaps(
                data["job"]["owner"], shown | {"pictures": sorted(pictures)}, pictures
            )
            kept[key] = cached
            while len(kept) > LAYERS_KEPT:
                kept.popitem(last=False)
        kept.move_to_end(key)
        return cached


async def job(request: web.Request) -> web.Response:
    preview = await preview_of(request, job_id_of(request), fresh=True)
    return web.json_response(preview.data)


async def picture(request: web.Request) -> web.Response:
    name = request.match_info["name"]
    if name not in PICTURES:
        raise web.HTTPNotFound()
    preview = await preview_of(request, job_id_of(request), fresh=False)
    if name not in preview.pictures:
        raise web.HTTPNotFound(text="no layer of this job is stored yet")
    return web.Response(body=preview.pictures[name], content_type="image/png")


async def layer_view(request: web.Request) -> web.Response:
    return web.json_response((await layer_maps_of(request)).data)


async def layer_picture(request: web.Request) -> web.Response:
    name = request.match_info["name"]
    drawn = await layer_maps_of(request)
    if name not in drawn.pictures:
        raise web.HTTPNotFound(text=f"no map {name!r}")
    return web.Response(body=drawn.pictures[name], content_type="image/png")


async def result_file(request: web.Request) -> web.Response:
    """One file of the job's result, fetched for this user (the coordinator refuses another
    user's job and a path not in the result): a picture shown, anything else downloaded."""
    job_id, path = job_id_of(request), request.match_info["path"]
    arrays = (await asked(request.app[FEED], request[USER], "result", job_id, paths=[path]))[1]
    file = PurePosixPath(path)
    shown = "inline" if file.suffix == ".png" else "attachment"
    return web.Response(
        body=arrays[path].tobytes(),
        content_type=FILE_TYPES.get(file.suffix, "application/octet-stream"),
        headers={"Content-Disposition": f'{shown}; filename="{file.name}"'},
    )


def batches(sizes: dict[str, int], limit: int) -> Iterator[list[str]]:
    """The result's paths in order, in runs of at most ``limit`` bytes (a larger file alone)."""
    batch: list[str] = []
    total = 0
    for path, size in sizes.items():
        if batch and total + size > limit:
            yield batch
            batch, total = [], 0
        batch.append(path)
        total += size
    if batch:
        yield batch


class Chunks(io.RawIOBase):
    """A write-only stream that keeps what was written until taken: a zip written into it
    goes to the browser file by file."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        self.chunks.append(bytes(data))
        return len(self.chunks[-1])

    def take(self) -> list[bytes]:
        taken, self.chunks = self.chunks, []
        return taken


async def result_zip(request: web.Request) -> web.StreamResponse:
    """Every file of the job's result as one zip (``JOB/…``, the layout ``inkjet result``
    writes), streamed as the parts arrive: stored, not compressed again (the layer files
    and pictures are compressed already)."""
    feed, user, job_id = request.app[FEED], request[USER], job_id_of(request)
    sizes = (await preview_of(request, job_id, fresh=True)).data["result_files"]
    parts = list(batches(sizes, ZIP_BATCH_BYTES))
    paths = parts[0] if parts else []
    arrays = (await asked(feed, user, "result", job_id, paths=paths))[1]  # refused: a status
    response = web.StreamResponse(
        headers={
            "Content-Type": "application/zip",
            "Content-Disposition": f'attachment; filename="{job_id}.zip"',
        }
    )
    await response.prepare(request)
    sink = Chunks()
    with zipfile.ZipFile(sink, "w", zipfile.ZIP_STORED) as archive:
        for number, paths in enumerate(parts):
            if number:
                arrays = (await asked(feed, user, "result", job_id, paths=paths))[1]
            for path in paths:  # each file copied once, into the stream
                archive.writestr(f"{job_id}/{path}", memoryview(arrays[path]))
                for chunk in sink.take():
                    await response.write(chunk)
    for chunk in sink.take():  # the zip's directory
        await response.write(chunk)
    await response.write_eof()
    return response


async def cancel(request: web.Request) -> web.Response:
    if request.headers.get(CANCEL_HEADER) != "cancel":
        raise web.HTTPForbidden(text=f"a cancel must carry the header {CANCEL_HEADER}: cancel")
    job_id = job_id_of(request)
    answer = (await asked(request.app[FEED], request[USER], "cancel", job_id))[0]
    log.info("job %s: cancel asked by %s: %s", job_id, request[USER], answer["status"])
    return web.json_response(answer)


async def events(request: web.Request) -> web.StreamResponse:
    """Server-sent events: a job of this user changed, or workers came or went."""
    feed, user = request.app[FEED], request[USER]
    response = web.StreamResponse(
        headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store"}
    )
    await response.prepare(request)
    queue: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
    feed.streams.add(queue)
    try:
        await response.write(b"retry: 2000\n\n")
        while True:
            try:
                event = await asyncio.wait_for(queue.get(), HEARTBEAT_SECONDS)
            except TimeoutError:
                await response.write(b": still here\n\n")
                continue
            if "job" in event and not await feed.may_see(user, event["job"]):
                continue
            event["sent"] = time.time()
            payload = json.dumps(event)
            await response.write(f"event: {event['event']}\ndata: {payload}\n\n".encode())
    except (ConnectionResetError, asyncio.CancelledError):
        pass
    finally:
        feed.streams.discard(queue)
    return response


def application(feed: Feed) -> web.Application:
    app = web.Application(middlewares=[identify])
    app[FEED], app[PREVIEWS], app[LOCKS], app[FINISHED] = feed, {}, {}, {}
    app[LAYERS], app[SETTINGS] = OrderedDict(), {}
    app.add_routes(
        [
            web.get("/", index),
            web.get("/static/{name}", static),
            web.get("/favicon.ico", no_icon),
            web.get("/api/me", me),
            web.get("/api/jobs", jobs),
            web.get("/api/jobs/{job}", job),
            web.get("/api/jobs/{job}/layers/{controller}/{layer:\\d+}", layer_view),
            web.post("/api/jobs/{job}/cancel", cancel),
            web.get("/jobs/{job}/{name}.png", picture),
            web.get("/jobs/{job}/layers/{controller}/{layer:\\d+}/{name}.png", layer_picture),
            web.get("/jobs/{job}/results.zip", result_zip),
            web.get("/jobs/{job}/files/{path:.+}", result_file),
            web.get("/events", events),
        ]
    )
    return app
