"""``reflectvlm view DIR``: the episode viewer's pages over run directories on disk,
with no Redis and no other service (a finished or running ``reflectvlm eval --out DIR``,
or a folder of such directories)."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI

from services.common import VERSION
from services.common.http import create_app

from .catalog import DirectoryCatalog
from .pages import root_redirect, viewer_router


def training_runs_under(root: Path) -> list[tuple[str, Path]]:
    """The training runs the viewer can draw: directories at or under ``root`` whose
    metrics files :func:`orchestrator.training_curves.find_metrics` finds (a trainer's
    output, or a DAgger run with one per iteration), named by their path under ``root``."""
    from ..training_curves import find_metrics

    runs: list[tuple[str, Path]] = []
    for candidate in [root, *sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))]:
        try:
            if find_metrics(candidate):
                runs.append((candidate.name if candidate != root else (root.resolve().name or "run"), candidate))
        except OSError:  # unreadable: not listed
            continue
    return runs


def create_viewer_app(root: Path) -> FastAPI:
    """The viewer over ``root`` (:class:`~.catalog.NotARunDirectory` when it holds no evaluation)."""
    catalog = DirectoryCatalog(Path(root))
    app = create_app("ReflectVLM viewer", VERSION)
    app.include_router(viewer_router(catalog, training=lambda: training_runs_under(catalog.root)))
    app.add_api_route("/", root_redirect, include_in_schema=False)
    app.state.catalog = catalog
    return app
