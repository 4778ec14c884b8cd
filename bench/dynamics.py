"""Dynamics server speed: latency of one imagined frame (``/v1/imagine``, one action)
by number of denoising steps (5, 10, 20), then throughput with 1, 4 and 16
concurrent clients (and the mean batch the server formed).

    .venv/bin/python bench/dynamics.py [--checkpoint DIR | --url http://127.0.0.1:8003]
                                       [--duration 10] [--latency-calls 5] [--steps 5,10,20]
                                       [--throughput-steps 10] [--image-size 224]

Without ``--url`` the server runs in this process under uvicorn on loopback (the
clients are threads in the same process, so they share its GIL; ``--url`` measures
a separate server). Without ``--checkpoint`` the settings' checkpoint is served; if
that directory does not exist yet, an untrained model of the embedded default's
sizes is built in a temporary directory (the output says so; its speed is the
trained model's). Prints a JSON object and a table.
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

CONCURRENCY = (1, 4, 16)
ACTIONS = ["pick up red", "insert blue", "put down green", "reorient orange"]


def make_bodies(n: int, side: int, steps: int) -> list[bytes]:
    rng = np.random.default_rng(0)
    return [json.dumps({"image": encode_image(scene(rng, side)).model_dump(), "action": ACTIONS[i % len(ACTIONS)],
                        "num_inference_steps": steps, "seed": i}).encode() for i in range(n)]


def post(client: httpx.Client, body: bytes) -> httpx.Response:
    return client.post("/v1/imagine", content=body, headers={"content-type": "application/json"})


def batch_counters(client: httpx.Client) -> tuple[float, float]:
    """(sum, count) of the server's batch-size histogram."""
    from prometheus_client.parser import text_string_to_metric_families

    total = count = 0.0
    for family in text_string_to_metric_families(client.get("/metrics").text):
        for sample in family.samples:
            if sample.name == "reflectvlm_dyn_batch_size_sum":
                total = sample.value
            elif sample.name == "reflectvlm_dyn_batch_size_count":
                count = sample.value
    return total, count


def latency(url: str, side: int, steps: int, calls: int) -> dict:
    bodies = make_bodies(calls, side, steps)
    times, server = [], []
    with httpx.Client(base_url=url, timeout=600) as client:
        post(client, bodies[0]).raise_for_status()  # warm this step count
        for body in bodies:
            t0 = time.perf_counter()
            resp = post(client, body)
            times.append(time.perf_counter() - t0)
            resp.raise_for_status()
            server.append(resp.json()["latency_ms"])
    return {"num_inference_steps": steps, **stats_ms(times),
            "server_latency_ms_median": round(statistics.median(server), 2)}


def throughput(url: str, bodies: list[bytes], clients: int, duration: float) -> dict:
    stop = threading.Event()
    done, errors, lat = [0] * clients, [0] * clients, [[] for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)

    def worker(k: int) -> None:
        with httpx.Client(base_url=url, timeout=600) as client:
            barrier.wait()
            i = k
            while not stop.is_set():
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
        while time.perf_counter() < started + duration:
            time.sleep(0.05)
        stop.set()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - started
        after = batch_counters(probe)
    batches = after[1] - before[1]
    return {"clients": clients, "frames": sum(done), "errors": sum(errors), "seconds": round(elapsed, 2),
            "frames_per_s": round(sum(done) / elapsed, 3),
            "latency": stats_ms([x for xs in lat for x in xs]) if any(lat) else None, "batches": int(batches),
            "mean_batch_size": round((after[0] - before[0]) / batches, 2) if batches else None}


@contextmanager
def local_server(checkpoint: Path, overrides: dict):
    from services.common.settings import DynamicsServerSettings, load_settings
    from services.dynamics_server.app import create_dynamics_app

    settings = load_settings(DynamicsServerSettings, checkpoint=str(checkpoint), **overrides)
    with serve_locally(create_dynamics_app(settings), checkpoint) as url:
        yield url, settings


def untrained_checkpoint(directory: Path) -> Path:
    from services.dynamics_server.model import DynamicsModel

    DynamicsModel.build().save(directory)
    return directory


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="benchmark a running server instead of starting one")
    parser.add_argument("--checkpoint", help="checkpoint directory to serve (default: the settings' checkpoint)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per concurrency level")
    parser.add_argument("--latency-calls", type=int, default=5, help="sequential calls per step count")
    parser.add_argument("--steps", default="5,10,20", help="denoising step counts for the latency table")
    parser.add_argument("--throughput-steps", type=int, default=10, help="denoising steps in the throughput runs")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--max-batch-size", type=int, help="server setting (default from settings)")
    parser.add_argument("--max-wait-ms", type=float, help="server setting (default from settings)")
    parser.add_argument("--torch-threads", type=int, help="server setting (default from settings)")
    args = parser.parse_args()

    step_counts = [int(s) for s in args.steps.split(",") if s.strip()]
    notes: list[str] = []
    result: dict = {"image_size": args.image_size}
    with tempfile.TemporaryDirectory() as tmp:
        server_cm = None
        if args.url:
            url = args.url.rstrip("/")
            result["server"] = url
        else:
            from services.common.settings import DynamicsServerSettings, load_settings

            overrides = {k: v for k, v in (("max_batch_size", args.max_batch_size), ("max_wait_ms", args.max_wait_ms),
                                            ("torch_threads", args.torch_threads)) if v is not None}
            overrides["max_inference_steps"] = max([100, *step_counts, args.throughput_steps])
            default = load_settings(DynamicsServerSettings).checkpoint_path()
            checkpoint = Path(args.checkpoint) if args.checkpoint else default
            if not args.checkpoint and not checkpoint.is_dir():
                notes.append(f"{default} does not exist yet: serving an UNTRAINED model of the default's sizes "
                             "built in a temp dir (same speed as a trained one)")
                checkpoint = untrained_checkpoint(Path(tmp) / "dynamics-untrained")
            server_cm = local_server(checkpoint, overrides)
            url, settings = server_cm.__enter__()
            result["server"] = "in-process uvicorn on loopback (clients share its process)"
            result["checkpoint"] = str(checkpoint)
            result["settings"] = {"max_batch_size": settings.max_batch_size, "max_wait_ms": settings.max_wait_ms,
                                  "torch_threads": settings.torch_threads}
        try:
            result["latency"] = [latency(url, args.image_size, s, args.latency_calls) for s in step_counts]
            with httpx.Client(base_url=url, timeout=600) as client:
                probe = post(client, make_bodies(1, args.image_size, 1)[0])
                probe.raise_for_status()
                result["model_version"] = probe.json()["model_version"]
            bodies = make_bodies(16, args.image_size, args.throughput_steps)
            result["throughput_steps"] = args.throughput_steps
            result["throughput"] = [throughput(url, bodies, c, args.duration) for c in CONCURRENCY]
        finally:
            if server_cm is not None:
                server_cm.__exit__(None, None, None)
    by_clients = {t["clients"]: t["frames_per_s"] for t in result["throughput"]}
    result["speedup_16_vs_1"] = round(by_clients[16] / by_clients[1], 2) if by_clients[1] else None
    result["notes"] = notes
    print(json.dumps(result, indent=2))

    print(f"\nmodel {result['model_version']}; one imagined {args.image_size}x{args.image_size} frame at batch 1:")
    print("\n| denoising steps | median ms | p95 ms | server ms |\n|---|---|---|---|")
    for row in result["latency"]:
        print(f"| {row['num_inference_steps']} | {row['median_ms']} | {row['p95_ms']} | "
              f"{row['server_latency_ms_median']} |")
    print(f"\nthroughput at {args.throughput_steps} denoising steps:")
    print("\n| clients | frames/s | median ms | p95 ms | mean batch | errors |\n|---|---|---|---|---|---|")
    for t in result["throughput"]:
        lt = t["latency"] or {}
        print(f"| {t['clients']} | {t['frames_per_s']} | {lt.get('median_ms')} | {lt.get('p95_ms')} | "
              f"{t['mean_batch_size']} | {t['errors']} |")
    print(f"\nthroughput(16) / throughput(1) = {result['speedup_16_vs_1']}")
    for note in notes:
        print(f"note: {note}")


if __name__ == "__main__":
    main()
