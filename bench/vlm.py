"""VLM server speed: latency of one ``/v1/propose`` at batch 1, then throughput with
1, 4 and 16 concurrent clients (and the mean batch size the server formed).

    .venv/bin/python bench/vlm.py [--checkpoint DIR | --url http://127.0.0.1:8002]
                                  [--duration 10] [--latency-calls 30] [--image-size 224]

Without ``--url`` the server runs in this process under uvicorn on loopback (the
clients are threads in the same process, so they share its GIL; ``--url`` measures
a separate server). Without ``--checkpoint`` the settings' checkpoint is served; if
that directory does not exist yet, an untrained tiny model is built in a temporary
directory (the output says so). Prints a JSON object and a table. Every request
carries a frame of its own and every 10 share a goal frame, as an episode's steps
do (the colour-slot towers compute each image once: ``vision.TOKEN_CACHE_ENTRIES``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from _common import scene, serve_locally, stats_ms  # noqa: E402  (bench/ is this script's folder)

from services.common.images import encode_image  # noqa: E402

COLORS = ["blue", "orange", "green", "red"]
CONCURRENCY = (1, 4, 16)


EPISODE_STEPS = 10  # requests that share one goal frame, as the steps of an episode do
BODIES = 400  # distinct requests: no run here sends one twice, so no image cache flatters the figures


def make_bodies(n: int, side: int) -> list[bytes]:
    """``n`` propose bodies, each with a frame of its own; every ``EPISODE_STEPS`` share
    a goal frame (a server sees the same goal all through an episode)."""
    rng = np.random.default_rng(0)
    bodies = []
    for i in range(n):
        if i % EPISODE_STEPS == 0:
            goal = scene(rng, side)
        now = scene(rng, side)
        body = {
            "goal_image": encode_image(goal).model_dump(),
            "image": encode_image(now).model_dump(),
            "history": ["pick up red", "insert red"][: i % 3],
            "colors": COLORS,
        }
        bodies.append(json.dumps(body).encode())
    return bodies


def batch_counters(client: httpx.Client) -> tuple[float, float]:
    """(sum, count) of the server's batch-size histogram."""
    from prometheus_client.parser import text_string_to_metric_families

    total = count = 0.0
    for family in text_string_to_metric_families(client.get("/metrics").text):
        for sample in family.samples:
            if sample.name == "reflectvlm_vlm_batch_size_sum":
                total = sample.value
            elif sample.name == "reflectvlm_vlm_batch_size_count":
                count = sample.value
    return total, count


def post(client: httpx.Client, body: bytes) -> httpx.Response:
    return client.post("/v1/propose", content=body, headers={"content-type": "application/json"})


def latency(url: str, bodies: list[bytes], calls: int) -> dict:
    times = []
    with httpx.Client(base_url=url, timeout=120) as client:
        for i in range(calls):
            t0 = time.perf_counter()
            resp = post(client, bodies[i % len(bodies)])
            times.append(time.perf_counter() - t0)
            resp.raise_for_status()
        server = [post(client, body).json()["latency_ms"] for body in bodies[-6:-3]]
    return {**stats_ms(times), "server_latency_ms_median": round(statistics.median(server), 2)}


def throughput(url: str, bodies: list[bytes], clients: int, duration: float, max_requests: int) -> dict:
    stop = threading.Event()
    done, errors, lat = [0] * clients, [0] * clients, [[] for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)

    def worker(k: int) -> None:
        with httpx.Client(base_url=url, timeout=120) as client:
            barrier.wait()
            i = k
            while not stop.is_set() and (max_requests <= 0 or done[k] < max_requests):
                t0 = time.perf_counter()
                resp = post(client, bodies[i % len(bodies)])
                lat[k].append(time.perf_counter() - t0)
                if resp.status_code == 200:
                    done[k] += 1
                else:
                    errors[k] += 1
                i += clients

    with httpx.Client(base_url=url, timeout=30) as probe:
        before = batch_counters(probe)
        threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(clients)]
        for t in threads:
            t.start()
        barrier.wait()
        started = time.perf_counter()
        deadline = started + duration
        while any(t.is_alive() for t in threads) and time.perf_counter() < deadline:
            time.sleep(0.05)
        stop.set()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - started
        after = batch_counters(probe)
    batches = after[1] - before[1]
    return {
        "clients": clients,
        "requests": sum(done),
        "errors": sum(errors),
        "seconds": round(elapsed, 2),
        "requests_per_s": round(sum(done) / elapsed, 2),
        "latency": stats_ms([x for xs in lat for x in xs]) if any(lat) else None,
        "batches": int(batches),
        "mean_batch_size": round((after[0] - before[0]) / batches, 2) if batches else None,
    }


@contextmanager
def local_server(checkpoint: Path, settings_overrides: dict):
    from services.common.settings import VLMServerSettings, load_settings
    from services.vlm_server.app import create_vlm_app

    settings = load_settings(VLMServerSettings, checkpoint=str(checkpoint), **settings_overrides)
    with serve_locally(create_vlm_app(settings), checkpoint) as url:
        yield url, settings


def tiny_checkpoint(directory: Path) -> Path:
    from services.vlm_server.model import TinyLlavaSpec, VLMPolicy, build_processor, build_tiny_model, build_tokenizer

    spec = TinyLlavaSpec()
    tok = build_tokenizer()
    VLMPolicy(build_tiny_model(spec, tok), build_processor(tok, spec), "tiny-untrained").save(directory)
    return directory


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="benchmark a running server instead of starting one")
    parser.add_argument("--checkpoint", help="checkpoint directory to serve (default: the settings' checkpoint)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per concurrency level")
    parser.add_argument("--requests", type=int, default=0, help="stop each client after N requests (0: no limit)")
    parser.add_argument("--latency-calls", type=int, default=30)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--max-batch-size", type=int, help="server setting (default from settings)")
    parser.add_argument("--max-wait-ms", type=float, help="server setting (default from settings)")
    parser.add_argument("--torch-threads", type=int, help="server setting (default from settings)")
    args = parser.parse_args()

    bodies = make_bodies(BODIES, args.image_size)
    notes = []
    result: dict = {"image_size": args.image_size, "colors": len(COLORS), "candidates": 4 * len(COLORS) + 1}
    with tempfile.TemporaryDirectory() as tmp:
        if args.url:
            server_cm = None
            url = args.url.rstrip("/")
            result["server"] = url
        else:
            from services.common.settings import VLMServerSettings, load_settings

            overrides = {k: v for k, v in (("max_batch_size", args.max_batch_size), ("max_wait_ms", args.max_wait_ms),
                                            ("torch_threads", args.torch_threads)) if v is not None}
            default = load_settings(VLMServerSettings).checkpoint_path()
            checkpoint = Path(args.checkpoint) if args.checkpoint else default
            if not args.checkpoint and not checkpoint.is_dir():
                notes.append(f"{default} does not exist yet: serving an UNTRAINED tiny model built in a temp dir")
                checkpoint = tiny_checkpoint(Path(tmp) / "tiny-untrained")
            server_cm = local_server(checkpoint, overrides)
            url, settings = server_cm.__enter__()
            result["server"] = "in-process uvicorn on loopback (clients share its process)"
            result["checkpoint"] = str(checkpoint)
            result["settings"] = {"max_batch_size": settings.max_batch_size, "max_wait_ms": settings.max_wait_ms,
                                  "torch_threads": settings.torch_threads}
        try:
            with httpx.Client(base_url=url, timeout=30) as client:
                result["model_version"] = client.get("/v1/models").json()["data"][0]["id"]
            for body in bodies[-3:]:  # warm the path
                with httpx.Client(base_url=url, timeout=120) as client:
                    post(client, body).raise_for_status()
            result["latency_batch1"] = latency(url, bodies, args.latency_calls)
            rest = bodies[args.latency_calls:-3]
            result["throughput"] = [throughput(url, rest, c, args.duration, args.requests) for c in CONCURRENCY]
        finally:
            if server_cm is not None:
                server_cm.__exit__(None, None, None)
    by_clients = {t["clients"]: t["requests_per_s"] for t in result["throughput"]}
    result["speedup_16_vs_1"] = round(by_clients[16] / by_clients[1], 2) if by_clients[1] else None
    result["notes"] = notes
    print(json.dumps(result, indent=2))

    lat = result["latency_batch1"]
    print(f"\nmodel {result['model_version']}; propose latency at batch 1: median {lat['median_ms']} ms, "
          f"p95 {lat['p95_ms']} ms (server-side {lat['server_latency_ms_median']} ms)")
    print("\n| clients | requests/s | median ms | p95 ms | mean batch | errors |")
    print("|---|---|---|---|---|---|")
    for t in result["throughput"]:
        lt = t["latency"] or {}
        print(f"| {t['clients']} | {t['requests_per_s']} | {lt.get('median_ms')} | {lt.get('p95_ms')} | "
              f"{t['mean_batch_size']} | {t['errors']} |")
    print(f"\nthroughput(16) / throughput(1) = {result['speedup_16_vs_1']}")
    for note in notes:
        print(f"note: {note}")


if __name__ == "__main__":
    main()
