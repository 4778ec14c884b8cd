"""DAgger rollouts per minute with 1, 2 and 4 worker processes, through the real
Redis queue (RQ) and real ``reflectvlm worker`` processes (simulator and VLM in each).

    .venv/bin/python bench/dagger.py [--workers 1,2,4] [--jobs 8] [--max-steps 20] [--p 0.5]
                                     [--checkpoint models/vlm-default] [--redis-url redis://127.0.0.1:6379/0]

For each worker count: the same ``--jobs`` rollout jobs (training boards, init seed 0,
the same learner/expert coin flips) go on a fresh queue into a fresh directory, W
burst workers start, and the clock runs until every job directory is complete.
``rollouts_per_min`` counts from the workers' start (start-up, model load and scene
compiles included); ``steady_per_min`` from the first job's start to the last job's
end. Each worker uses one torch thread. Prints a JSON object and a table. Redis keys
of the bench are deleted afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")


def run_config(workers: int, args, out_root: Path, run: str) -> dict:
    import redis

    from orchestrator.dagger.jobs import JobQueue, RolloutJob
    from orchestrator.dagger.rollouts import JOB_FILE, complete_jobs
    from orchestrator.settings import WorkerSettings
    from services.vlm_server.model import checkpoint_version

    tag = f"bench-{uuid.uuid4().hex[:8]}"
    settings = WorkerSettings(redis_url=args.redis_url, queue=tag, torch_threads=1, heartbeat_ttl_s=30)
    out = out_root / f"w{workers}"
    checkpoint = Path(args.checkpoint).resolve()
    version = checkpoint_version(checkpoint) if args.p > 0 else None
    jobs = [RolloutJob(run=run, iteration=1, task_seed=seed, init_seed=0, checkpoint=str(checkpoint),
                       out_dir=str(out), p=args.p, horizon=5, max_steps=args.max_steps, image_size=224,
                       model_version=version) for seed in range(args.first_task, args.first_task + args.jobs)]
    queue = JobQueue(settings)
    queue.enqueue(jobs)
    env = dict(os.environ, **settings.to_env())
    logs = out_root / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    started = time.time()
    procs = [subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "worker", "--burst", "--name", f"{tag}-{i}"],
                              cwd=ROOT, env=env, stdout=open(logs / f"{tag}-{i}.log", "ab"), stderr=subprocess.STDOUT,
                              start_new_session=True) for i in range(workers)]
    try:
        deadline = started + args.timeout
        while len(complete_jobs(out)) < len(jobs):
            if time.time() > deadline:
                raise TimeoutError(f"{workers} worker(s): {len(complete_jobs(out))}/{len(jobs)} jobs after "
                                   f"{args.timeout:.0f} s; logs in {logs}")
            if all(p.poll() is not None for p in procs) and len(complete_jobs(out)) < len(jobs):
                raise RuntimeError(f"every worker exited with jobs left; logs in {logs}")
            time.sleep(0.2)
        wall = time.time() - started
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        client = redis.Redis.from_url(args.redis_url)
        for pattern in (f"*{tag}*", f"*{run}*"):  # the queue's keys, the jobs' keys
            for key in client.scan_iter(pattern):
                client.delete(key)
        client.srem("rq:queues", f"rq:queue:{tag}")
        client.close()
    spans, steps = [], 0
    for path in complete_jobs(out).values():
        info = json.loads((path / JOB_FILE).read_text())["outcome"]
        end = (path / JOB_FILE).stat().st_mtime
        spans.append((end - info["wall_s"], end))
        steps += info["steps"]
    steady = max(e for _, e in spans) - min(s for s, _ in spans)
    return {"workers": workers, "jobs": len(jobs), "steps": steps, "wall_s": round(wall, 2),
            "rollouts_per_min": round(60 * len(jobs) / wall, 2),
            "steady_per_min": round(60 * len(jobs) / steady, 2) if steady > 0 else None,
            "steps_per_s": round(steps / wall, 2)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="1,2,4", help="worker counts to measure, comma-separated")
    parser.add_argument("--jobs", type=int, default=8, help="rollout jobs per worker count")
    parser.add_argument("--max-steps", type=int, default=20)
    parser.add_argument("--p", type=float, default=0.5, help="probability of the learner's action")
    parser.add_argument("--first-task", type=int, default=0, help="boards first-task .. first-task+jobs-1")
    parser.add_argument("--checkpoint", default=str(ROOT / "models" / "vlm-default"))
    parser.add_argument("--redis-url", default=os.environ.get("REFLECTVLM_WORKER_REDIS_URL",
                                                              "redis://127.0.0.1:6379/0"))
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per worker count at most")
    parser.add_argument("--keep", action="store_true", help="keep the rollout directories (printed)")
    args = parser.parse_args()

    out_root = Path(tempfile.mkdtemp(prefix="bench-dagger-"))
    try:
        run = f"bench{uuid.uuid4().hex[:8]}"  # one run key: every worker count runs the same episodes
        rows = [run_config(int(w), args, out_root, run) for w in args.workers.split(",") if w.strip()]
    finally:
        if not args.keep:
            shutil.rmtree(out_root, ignore_errors=True)
    result = {"bench": "dagger", "checkpoint": args.checkpoint, "p": args.p, "max_steps": args.max_steps,
              "cpus": os.cpu_count(), "results": rows}
    if args.keep:
        result["out"] = str(out_root)
    print(json.dumps(result, indent=2))
    print()
    print("| workers | jobs | steps | wall s | rollouts/min | steady rollouts/min | steps/s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['workers']} | {r['jobs']} | {r['steps']} | {r['wall_s']} | {r['rollouts_per_min']} | "
              f"{r['steady_per_min']} | {r['steps_per_s']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
