"""Screenshots of the episode viewer's three pages (the evaluations, one evaluation's
episodes, one episode at a step) in Debian's headless chromium, for the docs.

    .venv/bin/python scripts/viewer_screenshots.py RUN_DIR --episode MODE_TASK_INIT [--step N] [--out docs/images]

RUN_DIR is what ``reflectvlm view`` takes (a run directory or a folder of them).
"""

from __future__ import annotations

import argparse
import shutil
import socket
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--evaluation", help="the evaluation's id in the viewer (default: the first listed)")
    parser.add_argument("--episode", required=True, help="episode key, e.g. reflect-sim_1000005_0")
    parser.add_argument("--step", type=int, default=0)
    parser.add_argument("--out", default="docs/images")
    args = parser.parse_args()

    import uvicorn
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    from orchestrator.viewer.app import create_viewer_app

    app = create_viewer_app(Path(args.run_dir))
    evaluation = args.evaluation or app.state.catalog.evaluations()[0].id
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.bind(("127.0.0.1", 0))
    base = f"http://127.0.0.1:{sock.getsockname()[1]}"
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True).start()
    time.sleep(1.0)

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,1000", "--hide-scrollbars"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver") or "/usr/bin/chromedriver"), options=options)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pages = {
        "viewer-evaluations.png": "/ui",
        "viewer-episodes.png": f"/ui/evaluations/{evaluation}",
        "viewer-episode.png": f"/ui/evaluations/{evaluation}/episodes/{args.episode}?step={args.step}",
    }
    try:
        for name, path in pages.items():
            driver.get(base + path)
            time.sleep(1.5)  # the frames load
            driver.save_screenshot(str(out / name))
            print(f"wrote {out / name} ({base + path})")
    finally:
        driver.quit()
        server.should_exit = True
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
