"""A service that will never be ready, and a bad setting, end a command at once with
one line that says why (issue 20, defect 4)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def run_cli(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> tuple[subprocess.CompletedProcess,
                                                                                          float]:
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "MUJOCO_GL": "egl", **(env or {})})
    return proc, time.monotonic() - started


def test_a_vlm_server_that_cannot_load_its_checkpoint_ends_eval_with_its_reason(tmp_path) -> None:
    missing = tmp_path / "no-such-checkpoint"
    proc, seconds = run_cli("eval", "--mode", "propose", "--tasks", "eval100", "--limit", "1", "--concurrency", "1",
                            "--sim-workers", "1", "--checkpoint", str(missing), "--out", str(tmp_path / "out"),
                            "--quiet")
    assert proc.returncode == 2, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("reflectvlm eval: vlm-server on http://127.0.0.1:") and "will not become ready" in last
    assert str(missing) in last and "Traceback" not in proc.stderr
    assert seconds < 60  # it waited for the server's reason, not for the 300 s start timeout


def test_a_bad_setting_is_one_line_without_a_traceback(tmp_path) -> None:
    proc, _ = run_cli("eval", "--mode", "propose", "--tasks", "eval100", "--limit", "1", "--in-process",
                      "--out", str(tmp_path / "out"), "--quiet", env={"REFLECTVLM_VLM_DEVICE": "gpu"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "reflectvlm eval: invalid VLMServerSettings: REFLECTVLM_VLM_DEVICE: got 'gpu', expected 'auto', 'cpu' or "
        "'cuda'"]
    served, _ = run_cli("serve", "vlm-server", "--port", "0", env={"REFLECTVLM_VLM_DEVICE": "gpu"}, timeout=60)
    assert served.returncode == 2 and "Traceback" not in served.stderr
    assert served.stderr.strip().endswith("REFLECTVLM_VLM_DEVICE: got 'gpu', expected 'auto', 'cpu' or 'cuda'")
