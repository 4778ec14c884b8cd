"""``reflectvlm/Assembly-v0`` (orchestrator/envs): gymnasium's own checker, a vector
env in worker processes, the same frames as a real sim worker's ``/v1/step`` under
uvicorn on loopback (in-process and HTTP-backed), seeding, and bad input."""

from __future__ import annotations

import functools
import multiprocessing
import os
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")  # inherited by the vector env's worker processes

import gymnasium as gym  # noqa: E402
import httpx  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import orchestrator.envs  # noqa: E402, F401  (registers the env)
from orchestrator.clients import HttpSimClient  # noqa: E402
from orchestrator.envs import ASSEMBLY_ENV_ID  # noqa: E402
from orchestrator.envs.assembly import (  # noqa: E402
    DONE_INDEX,
    NUM_ACTIONS,
    AssemblyEnv,
    action_index,
    action_mask,
    action_text,
)
from orchestrator.episode import MAX_STEPS  # noqa: E402
from services.common.actions import VERBS, ActionError, legal_actions  # noqa: E402
from services.common.images import decode_image  # noqa: E402
from services.common.schemas import MAX_PIECES, TaskSpec  # noqa: E402
from services.common.settings import SimWorkerSettings  # noqa: E402
from services.sim_worker.app import create_sim_app  # noqa: E402
from tests.helpers import serve_app  # noqa: E402

SMALL = 64  # image side of the tests that do not compare against the worker's default size
EXPERT_TASK, EXPERT_INIT = 1, 0  # 4 pieces, solved by the expert in 4 steps
RANDOM_TASK, RANDOM_INIT = 1, 2
RANDOM_STEPS, RANDOM_RNG_SEED = 8, 5  # 4 of the 8 execute, one of each verb; the rest are refused


# --------------------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="module")
def sim_url():
    settings = SimWorkerSettings(port=0, default_image_size=224, auth_token=None)
    with serve_app(create_sim_app(settings)) as url:
        yield url


@pytest.fixture(scope="module")
def post(sim_url):
    """``post(path, body)``: the worker's 200 answer as JSON (raw HTTP: no project client)."""
    with httpx.Client(base_url=sim_url, timeout=60.0) as client:

        def post_ok(path: str, body: dict) -> dict:
            resp = client.post(path, json=body)
            assert resp.status_code == 200, f"{path} answered {resp.status_code}: {resp.text[:500]}"
            return resp.json()

        yield post_ok


def worker_rollout(post, task: int, init_seed: int, actions: list[str] | None) -> dict:
    """``actions`` (or the expert's, when None) through ``/v1/reset`` and ``/v1/step``
    with the worker's own default image size: its frames, flags and actions."""
    spec = {"seed": task}
    reset = post("/v1/reset", {"task": spec, "init_seed": init_seed})
    state, success = reset["state"], False
    out = {"goal": decode_image(reset["goal_image"]), "frames": [decode_image(reset["image"])],
           "colors": reset["colors"], "actions": [], "executed": []}
    for i in range(MAX_STEPS):
        if actions is not None and i == len(actions):
            break
        action = post("/v1/expert", {"task": spec, "state": state})["action"] if actions is None \
            else actions[i]
        step = post("/v1/step", {"task": spec, "state": state, "action": action})
        state, success = step["state"], step["success"]
        out["actions"].append(action)
        out["executed"].append(step["executed"])
        out["frames"].append(decode_image(step["image"]))
        if success or (actions is None and action == "done"):
            break
    out["success"] = success
    return out


def gym_rollout(env: gym.Env, task: int, init_seed: int, actions: list[str | int]) -> dict:
    obs, info = env.reset(options={"task": task, "init_seed": init_seed})
    out = {"goal": obs["goal_image"], "frames": [obs["image"]], "colors": info["colors"], "executed": [],
           "rewards": [], "terminated": False, "success": False}
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        out["frames"].append(obs["image"])
        out["executed"].append(info["executed"])
        out["rewards"].append(reward)
        out["terminated"], out["success"] = terminated, info["success"]
        if terminated or truncated:
            break
    return out


def assert_same_rollout(got: dict, want: dict) -> None:
    assert got["colors"] == want["colors"]
    assert np.array_equal(got["goal"], want["goal"]), "goal images differ"
    assert len(got["frames"]) == len(want["frames"])
    for i, (a, b) in enumerate(zip(got["frames"], want["frames"], strict=True)):
        assert a.shape == b.shape and a.dtype == np.uint8
        assert np.array_equal(a, b), f"frame {i} differs in {int((a != b).any(axis=2).sum())} pixels"
    assert got["executed"] == want["executed"]
    assert got["success"] == want["success"]


@pytest.fixture(scope="module")
def expert_reference(post):
    ref = worker_rollout(post, EXPERT_TASK, EXPERT_INIT, None)
    assert ref["success"], "the expert should solve the board within the step limit"
    return ref


@pytest.fixture(scope="module")
def random_reference(post):
    colors = post("/v1/describe", {"task": {"seed": RANDOM_TASK}})["colors"]
    rng = np.random.default_rng(RANDOM_RNG_SEED)
    moves = legal_actions(colors)[:-1]  # every verb on every piece; done would end it at once
    actions = [moves[int(rng.integers(len(moves)))] for _ in range(RANDOM_STEPS)]
    ref = worker_rollout(post, RANDOM_TASK, RANDOM_INIT, actions)
    assert 0 < sum(ref["executed"]) < RANDOM_STEPS, "the rollout should mix executed and refused steps"
    return ref


@pytest.fixture(scope="module")
def local_env():
    env = gym.make(ASSEMBLY_ENV_ID)
    yield env
    env.close()


@pytest.fixture(scope="module")
def http_env(sim_url):
    env = gym.make(ASSEMBLY_ENV_ID, sim=sim_url)
    yield env
    env.close()


# --------------------------------------------------------------------------- gymnasium's contract


def test_check_env_passes_without_warnings():
    env = gym.make(ASSEMBLY_ENV_ID, image_size=SMALL, render_mode="rgb_array")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        gym_warnings = [str(w.message) for w in caught if "WARN" in str(w.message)]
        assert not gym_warnings, gym_warnings
    finally:
        env.close()


def test_spaces_and_defaults():
    env = AssemblyEnv(image_size=(96, 64))
    assert env.action_space == gym.spaces.Discrete(len(VERBS) * MAX_PIECES + 1) == gym.spaces.Discrete(NUM_ACTIONS)
    assert env.observation_space["image"].shape == env.observation_space["goal_image"].shape == (64, 96, 3)
    assert env.observation_space["image"].dtype == np.uint8
    assert env.max_steps == MAX_STEPS == 50
    env.close()  # never reset: no simulator was made, nothing to free
    env.close()


@pytest.mark.slow  # about 5 s: four worker processes import MuJoCo and build their scenes
def test_async_vector_env_of_four_resets_and_steps():
    # spawn: the workers start clean, whatever MuJoCo or uvicorn threads this test process runs
    envs = gym.vector.AsyncVectorEnv([functools.partial(AssemblyEnv, image_size=SMALL)] * 4, context="spawn")
    try:
        obs, info = envs.reset(seed=7)
        assert obs["image"].shape == obs["goal_image"].shape == (4, SMALL, SMALL, 3)
        assert info["action_mask"].shape == (4, NUM_ACTIONS)
        with AssemblyEnv(image_size=SMALL) as single:  # sub-env i is seeded 7 + i
            single_obs, single_info = single.reset(seed=8)
        assert np.array_equal(obs["image"][1], single_obs["image"])
        assert info["task_seed"][1] == single_info["task_seed"]
        for _ in range(3):
            actions = np.array([envs.single_action_space.sample(mask=mask) for mask in info["action_mask"]])
            obs, reward, terminated, truncated, info = envs.step(actions)
            assert obs["image"].shape == (4, SMALL, SMALL, 3)
            assert reward.shape == terminated.shape == truncated.shape == (4,)
    finally:
        envs.close()


def _reset_in_child(answers) -> None:
    try:
        AssemblyEnv(tasks=3, image_size=SMALL).reset(seed=0)
        answers.put("reset")
    except RuntimeError as exc:
        answers.put(str(exc))


def test_a_fork_of_a_rendering_process_is_told_to_spawn(small_env):
    """llvmpipe's EGL does not survive a fork: a forked worker would hang in its first
    render, so it is refused with the way out instead."""
    context = multiprocessing.get_context("fork")
    answers = context.Queue()
    child = context.Process(target=_reset_in_child, args=(answers,))
    child.start()
    try:
        answer = answers.get(timeout=60)
    finally:
        child.join(10)
        if child.is_alive():
            child.kill()
    assert "forked from process" in answer and "context='spawn'" in answer and "sim=URL" in answer


# --------------------------------------------------------------------------- the same as a sim worker


@pytest.mark.parametrize("backend", ["in-process", "http"])
def test_expert_rollout_matches_the_sim_worker(backend, expert_reference, local_env, http_env):
    env = local_env if backend == "in-process" else http_env
    got = gym_rollout(env, EXPERT_TASK, EXPERT_INIT, expert_reference["actions"])
    assert_same_rollout(got, expert_reference)
    assert got["terminated"] and got["rewards"] == [0.0] * (len(got["rewards"]) - 1) + [1.0]


@pytest.mark.parametrize("backend", ["in-process", "http"])
def test_random_rollout_matches_the_sim_worker(backend, random_reference, local_env, http_env):
    env = local_env if backend == "in-process" else http_env
    colors = random_reference["colors"]
    indices = [action_index(a, colors) for a in random_reference["actions"]]  # the index form this time
    got = gym_rollout(env, RANDOM_TASK, RANDOM_INIT, indices)
    assert_same_rollout(got, random_reference)
    assert sum(got["rewards"]) == float(random_reference["success"])


def test_http_env_equals_in_process_env(local_env, http_env):
    rollouts = []
    for env in (local_env, http_env):
        obs, info = env.reset(seed=11)
        frames, infos = [obs["image"]], [info]
        for _ in range(4):
            obs, _, terminated, truncated, info = env.step(env.unwrapped.expert().action)
            frames.append(obs["image"])
            infos.append(info)
            if terminated or truncated:
                break
        rollouts.append((frames, infos))
    (local_frames, local_infos), (http_frames, http_infos) = rollouts
    assert len(local_frames) == len(http_frames)
    assert all(np.array_equal(a, b) for a, b in zip(local_frames, http_frames, strict=True))
    for a, b in zip(local_infos, http_infos, strict=True):
        assert {k: v for k, v in a.items() if k != "action_mask"} == {k: v for k, v in b.items() if k != "action_mask"}


def test_http_backend_takes_a_client_object(sim_url):
    client = HttpSimClient(sim_url)
    env = AssemblyEnv(sim=client, tasks=3, image_size=SMALL)
    obs, info = env.reset(seed=0)
    assert info["task_seed"] == 3 and obs["image"].shape == (SMALL, SMALL, 3)
    env.close()  # not the env's to close: the client still answers
    assert client.describe(TaskSpec(seed=3)).colors == info["colors"]
    client.close()


# --------------------------------------------------------------------------- seeding


def test_same_seed_same_board_physics_and_images():
    a, b = AssemblyEnv(image_size=SMALL), AssemblyEnv(image_size=SMALL)
    runs = []
    for env in (a, b):
        obs, info = env.reset(seed=42)
        frames = [obs["image"], obs["goal_image"]]
        for step in range(3):
            obs, *_ = env.step(env.expert().action if step % 2 == 0 else "put down " + info["colors"][0])
            frames.append(obs["image"])
        runs.append((info, frames, env.state))
    (info_a, frames_a, state_a), (info_b, frames_b, state_b) = runs
    assert info_a["task_seed"] == info_b["task_seed"] and info_a["init_seed"] == info_b["init_seed"]
    assert all(np.array_equal(x, y) for x, y in zip(frames_a, frames_b, strict=True))
    assert state_a == state_b  # the physics, to the bit
    _, other = a.reset(seed=43)
    assert (other["task_seed"], other["init_seed"]) != (info_a["task_seed"], info_a["init_seed"])
    a.close()
    b.close()


def test_reset_options_and_task_sources():
    env = AssemblyEnv(tasks=[5, {"seed": 3}], image_size=SMALL)
    _, info = env.reset(seed=1)
    assert info["task_seed"] in (5, 3)
    _, forced = env.reset(seed=1, options={"task": TaskSpec(seed=1000005), "init_seed": 2})
    assert (forced["task_seed"], forced["init_seed"]) == (1000005, 2)
    _, drawn = env.reset(seed=1, options={"init_seed": 2})  # the task is still the seed's draw
    assert (drawn["task_seed"], drawn["init_seed"]) == (info["task_seed"], 2)
    env.close()
    fixed = AssemblyEnv(tasks=3, image_size=SMALL)
    assert {fixed.reset(seed=s)[1]["task_seed"] for s in range(3)} == {3}
    fixed.close()
    assert {t.seed for t in AssemblyEnv(tasks="seeds:10-12").tasks} == {10, 11, 12}


# --------------------------------------------------------------------------- actions, reward, ending


def test_index_helpers_follow_the_grammar():
    colors = ["yellow", "brown", "red"]
    mask = action_mask(colors)
    assert {action_index(a, colors) for a in legal_actions(colors)} == set(np.flatnonzero(mask).tolist())
    assert action_text(0, colors) == "pick up yellow"
    assert action_text(MAX_PIECES + 2, colors) == "put down red"
    assert action_text(3 * MAX_PIECES + 1, colors) == "insert brown"
    assert action_text(DONE_INDEX, colors) == "done" and action_index("Done.", colors) == DONE_INDEX
    assert all(action_index(action_text(i, colors), colors) == i for i in np.flatnonzero(mask))


def test_empty_colour_slot_is_a_refused_step():
    env = AssemblyEnv(tasks=3, image_size=SMALL)  # 2 pieces: slots 2-7 are empty
    obs, info = env.reset(seed=0)
    empty = 3 * MAX_PIECES + 5
    assert info["action_mask"][empty] == 0
    after, reward, terminated, truncated, step_info = env.step(empty)
    assert not step_info["executed"] and step_info["action"] is None
    assert "slot 5" in step_info["reason"] and "2 pieces" in step_info["reason"]
    assert np.array_equal(after["image"], obs["image"]) and step_info["step"] == 1
    assert (reward, terminated, truncated) == (0.0, False, False)
    with pytest.raises(ActionError, match=r"slot 5\) names no piece: this board has 2 pieces"):
        action_text(empty, info["colors"])
    env.close()


def test_done_terminates_and_max_steps_truncates():
    env = gym.make(ASSEMBLY_ENV_ID, tasks=3, image_size=SMALL, max_steps=3)
    _, info = env.reset(seed=0)
    put_down = "put down " + info["colors"][0]  # an empty hand: refused by the simulator, nothing moves
    for step in range(1, 4):
        _, reward, terminated, truncated, step_info = env.step(put_down)
        assert not step_info["executed"] and step_info["reason"]
        assert (reward, terminated, truncated) == (0.0, False, step == 3)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(put_down)
    env.reset(seed=0)
    _, reward, terminated, truncated, _ = env.step(DONE_INDEX)
    assert (reward, terminated, truncated) == (0.0, True, False)
    env.close()


def test_render_returns_the_current_frame():
    env = AssemblyEnv(tasks=3, image_size=SMALL, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert np.array_equal(frame, obs["image"]) and frame is not obs["image"]
    env.close()
    quiet = AssemblyEnv(tasks=3, image_size=SMALL)
    quiet.reset(seed=0)
    assert quiet.render() is None
    quiet.close()


# --------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def small_env():
    env = AssemblyEnv(tasks=3, image_size=SMALL)
    env.reset(seed=0)
    yield env
    env.close()


@pytest.mark.parametrize(("action", "expected"), [
    ("fly away", r"unknown action 'fly away': expected one of 'pick up <color>'.*'done'"),
    ("pick up chartreuse", r"unknown colour 'chartreuse'.*colours on this board are"),
    ("pick up", r"names no colour: expected 'pick up <color>'"),
    (NUM_ACTIONS, rf"action index {NUM_ACTIONS} is out of range: expected 0\.\.{NUM_ACTIONS - 1}"),
    (-1, rf"action index -1 is out of range: expected 0\.\.{NUM_ACTIONS - 1}"),
    (1.5, r"an action is an index in 0\.\.32 or an action text, got float 1\.5"),
    (None, r"an action is an index .* got NoneType"),
])
def test_bad_actions_say_what_was_expected_and_what_came(small_env, action, expected):
    steps = small_env.unwrapped._steps
    with pytest.raises(ActionError, match=expected):
        small_env.step(action)
    assert small_env.unwrapped._steps == steps  # nothing was spent


def test_unknown_text_colour_lists_the_board(small_env):
    with pytest.raises(ActionError) as err:
        small_env.step("insert blue")
    assert err.value.got == "blue" and tuple(err.value.valid) == tuple(small_env.colors)


def test_bad_construction_and_reset_arguments():
    with pytest.raises(ValueError, match="image_size .* 16..1024, got 8"):
        AssemblyEnv(image_size=8)
    with pytest.raises(ValueError, match="render_mode must be one of"):
        AssemblyEnv(render_mode="human")
    with pytest.raises(ValueError, match="unknown task set"):
        AssemblyEnv(tasks="nonsense")
    with pytest.raises(TypeError, match="sim must be None .* got object"):
        AssemblyEnv(sim=object()).reset(seed=0)
    env = AssemblyEnv(tasks=3, image_size=SMALL)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step"):
        env.step(0)
    with pytest.raises(ValueError, match="unknown reset option.*'seed_of_task'.*expected 'task', 'init_seed'"):
        env.reset(options={"seed_of_task": 1})
    with pytest.raises(ValueError, match="init_seed must be an int >= 0, got -2"):
        env.reset(options={"init_seed": -2})
    env.close()
