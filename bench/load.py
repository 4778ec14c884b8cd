"""Bounded concurrent load on the services, measured from outside: sim ``/v1/step``,
VLM ``/v1/propose``, ``/v1/reflect`` and ``/v1/chat/completions``, each with C clients
(default 32 and 128) for a fixed time, while a probe (a process of its own) asks
the loaded service's ``/healthz`` every 50 ms. Prints a JSON object and a table: requests, throughput,
p50/p99 latency, the status codes (a 503 counts as well-behaved only with
``Retry-After``), timeouts (a hang), the probe's p99, and the server's RSS before and
after.

    .venv/bin/python bench/load.py [--clients 32,128] [--duration 10] [--targets step,propose,reflect,chat]
                                   [--repeat 1]
                                   [--sim-url URL --vlm-url URL]

Without URLs it starts a sim worker and a VLM server (the shipped checkpoint, or
``--checkpoint``) as child processes, so the clients (asyncio, one thread) do not
share the servers' GIL. The machine's cores are shared by clients and servers: read
throughput as a ratio between rows of one run, not as a capacity.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402

from services.common.images import payload_to_data_url  # noqa: E402
from services.common.schemas import ImagePayload  # noqa: E402

TIMEOUT_S = 60.0  # a request still unanswered after this is counted as a hang
PROBE_EVERY_S = 0.05
TASK = {"seed": 1000005}


def rss_mb(pid: int | None) -> float | None:
    """Resident memory of a process from /proc (None where it cannot be read)."""
    if pid is None:
        return None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1000, 1)


def bodies(sim_url: str) -> dict[str, tuple[str, dict]]:
    """One request body per target, from a real reset of a real board."""
    reset = httpx.post(f"{sim_url}/v1/reset", json={"task": TASK, "init_seed": 0, "image_size": [224, 224]},
                       timeout=60).json()
    colors = reset["colors"]
    goal, image = reset["goal_image"], reset["image"]
    history = [f"pick up {colors[0]}"]
    chat_content = [{"type": "text", "text": f"Colors: {', '.join(colors)}. What is the next action?"},
                    *({"type": "image_url", "image_url": {"url": payload_to_data_url(ImagePayload(**p))}}
                      for p in (goal, image))]
    return {
        "step": ("/v1/step", {"task": TASK, "state": reset["state"], "action": f"pick up {colors[0]}",
                              "image_size": [64, 64]}),
        "propose": ("/v1/propose", {"goal_image": goal, "image": image, "history": history, "colors": colors}),
        "reflect": ("/v1/reflect", {"goal_image": goal, "image": image, "future_image": image, "history": history,
                                    "plan": [f"insert {colors[0]}"], "colors": colors}),
        "chat": ("/v1/chat/completions", {"model": "reflectvlm", "max_tokens": 8,
                                          "messages": [{"role": "user", "content": chat_content}]}),
    }


def probe(url: str, stop, out) -> None:
    """Asks ``url``/healthz every PROBE_EVERY_S until ``stop`` is set; puts the latencies
    and failures on ``out``. Runs in a process of its own, so the clients' event loop
    does not delay it: what it measures is the server's answer time."""
    latencies, failures = [], []
    with httpx.Client(timeout=5.0) as client:
        while not stop.is_set():
            started = time.perf_counter()
            try:
                resp = client.get(f"{url}/healthz")
                if resp.status_code != 200:
                    failures.append(str(resp.status_code))
            except httpx.HTTPError as exc:
                failures.append(type(exc).__name__)
            latencies.append(time.perf_counter() - started)
            time.sleep(PROBE_EVERY_S)
    out.put((latencies, failures))


async def load(url: str, path: str, body: dict, clients: int, duration: float) -> dict:
    """``clients`` concurrent loops of one request after another for ``duration`` seconds."""
    codes: dict[str, int] = {}
    latencies: list[float] = []
    bad_503 = 0
    deadline = time.monotonic() + duration
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)

    async with httpx.AsyncClient(timeout=TIMEOUT_S, limits=limits) as client:
        async def one_client() -> None:
            nonlocal bad_503
            while time.monotonic() < deadline:
                started = time.perf_counter()
                try:
                    resp = await client.post(f"{url}{path}", json=body)
                    key = str(resp.status_code)
                    if resp.status_code == 503:
                        if "retry-after" not in resp.headers:
                            bad_503 += 1
                        await asyncio.sleep(0.05)  # a polite client backs off (Retry-After is seconds)
                except httpx.TimeoutException:
                    key = "timeout"
                except httpx.HTTPError as exc:
                    key = type(exc).__name__
                latencies.append(time.perf_counter() - started)
                codes[key] = codes.get(key, 0) + 1

        started = time.perf_counter()
        await asyncio.gather(*(one_client() for _ in range(clients)))
        wall = time.perf_counter() - started
    return {"requests": len(latencies), "per_s": round(len(latencies) / wall, 1),
            "p50_ms": percentile(latencies, 0.5), "p99_ms": percentile(latencies, 0.99),
            "codes": codes, "503_without_retry_after": bad_503,
            "wall_s": round(wall, 1)}


def run_one(url: str, target: str, path: str, body: dict, clients: int, duration: float, pid: int | None) -> dict:
    context = multiprocessing.get_context("spawn")
    stop, out = context.Event(), context.Queue()
    rss_before = rss_mb(pid)
    prober = context.Process(target=probe, args=(url, stop, out), daemon=True)
    prober.start()
    result = asyncio.run(load(url, path, body, clients, duration))
    stop.set()
    probe_latencies, probe_failures = out.get(timeout=30)
    prober.join(10)
    result.update(target=target, clients=clients, rss_before_mb=rss_before, rss_after_mb=rss_mb(pid),
                  healthz_p50_ms=percentile(probe_latencies, 0.5), healthz_p99_ms=percentile(probe_latencies, 0.99),
                  healthz_failures=len(probe_failures))
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", default="32,128", help="concurrency levels, comma-separated")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of load per target and level")
    parser.add_argument("--targets", default="step,propose,reflect,chat")
    parser.add_argument("--repeat", type=int, default=1, help="run every target and level this many times over "
                        "(the same servers): whether RSS levels off")
    parser.add_argument("--sim-url", help="a running sim worker (default: start one)")
    parser.add_argument("--vlm-url", help="a running VLM server (default: start one)")
    parser.add_argument("--checkpoint", help="VLM checkpoint for the started server (default: the shipped one)")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    from orchestrator.processes import start_service

    levels = [int(c) for c in args.clients.split(",") if c.strip()]
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]
    started = []
    try:
        sim_url, vlm_url = args.sim_url, args.vlm_url
        pids: dict[str, int | None] = {"sim": None, "vlm": None}
        if not sim_url:
            started.append(start_service("sim-worker"))
            sim_url, pids["sim"] = started[-1].url, started[-1].process.pid
        if not vlm_url and set(targets) - {"step"}:
            env = {"REFLECTVLM_VLM_CHECKPOINT": args.checkpoint} if args.checkpoint else {}
            started.append(start_service("vlm-server", extra_env=env, timeout=300))
            vlm_url, pids["vlm"] = started[-1].url, started[-1].process.pid
        requests = bodies(sim_url)
        rows = []
        for target in [t for _ in range(args.repeat) for t in targets]:
            path, body = requests[target]
            url, pid = (sim_url, pids["sim"]) if target == "step" else (vlm_url, pids["vlm"])
            for clients in levels:
                rows.append(run_one(url, target, path, body, clients, args.duration, pid))
                print(f"{target} x {clients}: {rows[-1]['codes']}", file=sys.stderr)
    finally:
        for proc in reversed(started):
            proc.stop()
    print(json.dumps({"duration_s": args.duration, "rows": rows}, indent=2))
    print("\n| target | clients | requests | per s | p50 ms | p99 ms | codes | 503 w/o Retry-After | "
          "/healthz p99 ms | RSS MB before -> after |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        codes = ", ".join(f"{k}: {v}" for k, v in sorted(r["codes"].items()))
        print(f"| {r['target']} | {r['clients']} | {r['requests']} | {r['per_s']} | {r['p50_ms']} | {r['p99_ms']} | "
              f"{codes} | {r['503_without_retry_after']} | {r['healthz_p99_ms']} | "
              f"{r['rss_before_mb']} -> {r['rss_after_mb']} |")
    worst = max((r["healthz_p99_ms"] or 0) for r in rows) if rows else 0
    hangs = sum(r["codes"].get("timeout", 0) for r in rows)
    unexpected = sorted({k for r in rows for k in r["codes"]} - {"200", "503"})
    print(f"\nslowest /healthz p99 under load: {worst} ms; requests unanswered after {TIMEOUT_S:.0f} s: {hangs}; "
          f"other answers than 200 and 503: {unexpected or 'none'}")


if __name__ == "__main__":
    main()
