"""The episode viewer's pages, served under ``/ui`` by the orchestrator (its records in
Redis) and by ``reflectvlm view DIR`` (run directories on disk): the evaluations with
a comparison chart, one evaluation's episodes, one episode step by step. Server-rendered
HTML (Jinja2) with a little JavaScript for sorting, stepping and live updates (polling
the ``.json`` twins of the pages). Routes only translate: a :class:`~.catalog.Catalog`
reads, :mod:`.charts` draws. An unknown id is a 404 page saying what was not found.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates

from services.common.images import png_bytes_to_payload

from .catalog import API_EPISODES, Catalog, episode_key, episode_row, failure_cause, outcome
from .charts import success_chart_svg

TEMPLATES = Jinja2Templates(directory=str(Path(__file__).with_name("templates")))
POLL_MS = 2000  # how often a live page asks for news
MAX_COMPARED = 8  # evaluations in one comparison chart
OUTCOMES = ("success", "failure", "running")


def _json_for_script(value: Any) -> str:
    """JSON safe inside a <script> element (no ``</script>`` can close it early)."""
    return json.dumps(value).replace("</", "<\\/")


def _ago(ts: float | None) -> str:
    if not ts:
        return "-"
    seconds = max(0, int(time.time() - ts))
    for unit, size in (("d", 86400), ("h", 3600), ("min", 60)):
        if seconds >= size:
            return f"{seconds // size} {unit} ago"
    return f"{seconds} s ago"


class CatalogFrames:
    """A catalog's frames of one episode as a ``FrameSource`` (for the filmstrip drawing)."""

    def __init__(self, catalog: Catalog, evaluation_id: str, key: str):
        self.catalog, self.evaluation_id, self.key = catalog, evaluation_id, key

    def get(self, name: str):
        png = self.catalog.frame(self.evaluation_id, self.key, name)
        return None if png is None else png_bytes_to_payload(png)


def row_key(evaluation_id: str, record: dict) -> str:
    return record.get("episode_id", "") if evaluation_id == API_EPISODES else episode_key(record)


def viewer_router(catalog: Catalog, *, title: str = "ReflectVLM", training: Callable[[], list] | None = None
                  ) -> APIRouter:
    """The ``/ui`` pages over ``catalog``. ``training`` lists the training runs whose
    curves the training page shows (``[(name, run_dir)]``), when there are any."""
    router = APIRouter(prefix="/ui", include_in_schema=False)

    def page(request: Request, template: str, status_code: int = 200, **context: Any) -> HTMLResponse:
        return TEMPLATES.TemplateResponse(request, template, {"title": title, "poll_ms": POLL_MS, **context},
                                          status_code=status_code)

    def missing(request: Request, message: str) -> HTMLResponse:
        return page(request, "missing.html", status_code=404, message=message)

    @router.get("", response_class=HTMLResponse)
    @router.get("/", response_class=HTMLResponse)
    def evaluations_page(request: Request, compare: Annotated[list[str] | None, Query()] = None) -> HTMLResponse:
        views = catalog.evaluations()
        chosen = [v for v in views if v.id in (compare or [])][:MAX_COMPARED] or [v for v in views if v.success][:3]
        return page(request, "evaluations.html", evaluations=views, compared=[v.id for v in chosen],
                    chart=success_chart_svg([(v.id, v.success) for v in chosen]), ago=_ago)

    @router.get("/evaluations.json")
    def evaluations_json() -> JSONResponse:
        return JSONResponse([v.to_json() for v in catalog.evaluations()])

    @router.get("/chart.svg")
    def chart(ids: Annotated[list[str] | None, Query()] = None) -> Response:
        views = [v for v in (catalog.evaluation(i) for i in (ids or [])[:MAX_COMPARED]) if v is not None]
        return Response(success_chart_svg([(v.id, v.success) for v in views]), media_type="image/svg+xml")

    @router.get("/evaluations/{evaluation_id}", response_class=HTMLResponse)
    def episodes_page(request: Request, evaluation_id: str, mode: str = "", outcome_is: str = Query("", alias="outcome")
                      ) -> HTMLResponse:
        view = catalog.evaluation(evaluation_id)
        records = catalog.episodes(evaluation_id) if view else None
        if view is None or records is None:
            return missing(request, f"no evaluation {evaluation_id!r} (unknown, or its record expired)")
        if outcome_is and outcome_is not in OUTCOMES:
            return missing(request, f"outcome must be one of {', '.join(OUTCOMES)}, got {outcome_is!r}")
        rows = [episode_row(r, row_key(evaluation_id, r)) for r in records]
        modes = sorted({r["mode"] for r in rows if r["mode"]})
        shown = [r for r in rows if (not mode or r["mode"] == mode) and (not outcome_is or r["outcome"] == outcome_is)]
        return page(request, "episodes.html", view=view, rows=shown, total=len(rows), modes=modes, mode=mode,
                    outcome=outcome_is, outcomes=OUTCOMES, ago=_ago, live=view.state == "running")

    @router.get("/evaluations/{evaluation_id}/status.json")
    def evaluation_status(evaluation_id: str, since: int = Query(0, ge=0)) -> JSONResponse:
        view = catalog.evaluation(evaluation_id)
        records = catalog.episodes(evaluation_id) if view else None
        if view is None or records is None:
            return JSONResponse({"error": f"no evaluation {evaluation_id!r}"}, status_code=404)
        rows = [episode_row(r, row_key(evaluation_id, r)) for r in records]
        replace = evaluation_id == API_EPISODES  # their rows change state in place: send them all
        return JSONResponse({"evaluation": view.to_json(), "total": len(rows), "replace": replace,
                             "rows": rows if replace else rows[since:]})

    @router.get("/evaluations/{evaluation_id}/episodes/{key}", response_class=HTMLResponse)
    def episode_page(request: Request, evaluation_id: str, key: str, step: int = Query(0, ge=0)) -> HTMLResponse:
        record = catalog.episode(evaluation_id, key)
        if record is None:
            what = "evaluation" if catalog.evaluation(evaluation_id) is None else "episode"
            ident = evaluation_id if what == "evaluation" else key
            return missing(request, f"no {what} {ident!r} (unknown, or its record expired)")
        kept = catalog.frame(evaluation_id, key, "goal") is not None
        return page(request, "episode.html", evaluation_id=evaluation_id, key=key, record=record,
                    record_json=_json_for_script(record), frames_kept=kept, start=step,
                    cause=failure_cause(record), outcome=outcome(record),
                    video=catalog.media(evaluation_id, key, "mp4") is not None,
                    live=record.get("status") == "running")

    @router.get("/evaluations/{evaluation_id}/episodes/{key}/record.json")
    def episode_json(evaluation_id: str, key: str) -> JSONResponse:
        record = catalog.episode(evaluation_id, key)
        if record is None:
            return JSONResponse({"error": f"no episode {key!r} in evaluation {evaluation_id!r}"}, status_code=404)
        return JSONResponse(record)

    @router.get("/evaluations/{evaluation_id}/episodes/{key}/frames/{name}.png")
    def frame(request: Request, evaluation_id: str, key: str, name: str) -> Response:
        png = catalog.frame(evaluation_id, key, name)
        if png is None:
            return missing(request, f"no frame {name!r} of episode {key!r} (frames are kept for the first tasks "
                                    "only: reflectvlm eval --filmstrips N)")
        return Response(png, media_type="image/png", headers={"Cache-Control": "max-age=3600"})

    @router.get("/evaluations/{evaluation_id}/episodes/{key}/filmstrip.png")
    def filmstrip(request: Request, evaluation_id: str, key: str) -> Response:
        path = catalog.media(evaluation_id, key, "png")
        if path is not None:
            return FileResponse(path, media_type="image/png")
        record = catalog.episode(evaluation_id, key)
        if record is None or catalog.frame(evaluation_id, key, "goal") is None:
            return missing(request, f"no filmstrip of episode {key!r}: its frames were not kept")
        from ..filmstrip import render_filmstrip

        return Response(render_filmstrip(record, CatalogFrames(catalog, evaluation_id, key)), media_type="image/png")

    @router.get("/evaluations/{evaluation_id}/episodes/{key}/video.mp4")
    def video(request: Request, evaluation_id: str, key: str) -> Response:
        path = catalog.media(evaluation_id, key, "mp4")
        if path is None:
            return missing(request, f"no video of episode {key!r} (reflectvlm eval --video makes them)")
        return FileResponse(path, media_type="video/mp4")

    @router.get("/training", response_class=HTMLResponse)
    def training_page(request: Request) -> HTMLResponse:
        runs = training() if training is not None else []
        return page(request, "training.html", runs=[name for name, _ in runs])

    @router.get("/training/{name}.png")
    def training_curve(request: Request, name: str) -> Response:
        runs = dict(training() if training is not None else [])
        if name not in runs:
            return missing(request, f"no training run {name!r}")
        from ..training_curves import plot_training

        try:
            png = plot_training(runs[name])
        except (FileNotFoundError, NotADirectoryError) as exc:  # its metrics are gone since the listing
            return missing(request, str(exc))
        return Response(png, media_type="image/png")

    return router


def root_redirect() -> RedirectResponse:
    return RedirectResponse("/ui", status_code=307)


__all__ = ["CatalogFrames", "viewer_router", "root_redirect"]
