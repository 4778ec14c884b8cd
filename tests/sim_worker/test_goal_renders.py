"""Goal frames without rollouts: the same images an episode's reset gives, in shards
written whole and not rendered twice."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim_worker.assembly.env import AssemblyEnv, TaskConfig
from services.sim_worker.goal_renders import load_goal_shards, plan_shards, render_goal_shards


def test_a_goal_render_is_the_goal_image_of_that_reset():
    env = AssemblyEnv(TaskConfig(11))
    try:
        goal, _ = env.reset(3, (96, 96))
        env.reset(4, (96, 96))  # another episode in between changes nothing
        assert np.array_equal(env.render_goal(3, (96, 96)), goal)
        assert not np.array_equal(env.render_goal(4, (96, 96)), goal)  # another pose of the board
    finally:
        env.close()


def test_shards_are_written_once_and_read_back_in_order(tmp_path):
    first = render_goal_shards(20, 24, tmp_path, inits=2, shard_size=2, workers=1, size=64, progress=False)
    assert (first["shards"], first["rendered_shards"], first["rendered_goals"]) == (3, 3, 10)
    rows = list(load_goal_shards([tmp_path]))
    assert [(s, i) for s, i, _ in rows] == [(s, i) for s in range(20, 25) for i in range(2)]
    assert all(image.shape == (64, 64, 3) and image.dtype == np.uint8 for _, _, image in rows)
    env = AssemblyEnv(TaskConfig(23))
    try:
        assert np.array_equal(rows[7][2], env.reset(1, (64, 64))[0])
    finally:
        env.close()
    (tmp_path / plan_shards(20, 24, 2, 2)[1].name).unlink()  # as if the run had stopped there
    again = render_goal_shards(20, 24, tmp_path, inits=2, shard_size=2, workers=1, size=64, progress=False)
    assert (again["rendered_shards"], again["skipped_shards"], again["rendered_goals"]) == (1, 2, 4)


def test_bad_ranges_and_empty_directories_say_what_was_expected(tmp_path):
    with pytest.raises(ValueError, match="first <= last"):
        plan_shards(10, 5, 100, 1)
    with pytest.raises(ValueError, match="shard_size and inits must be >= 1"):
        plan_shards(0, 5, 0, 1)
    with pytest.raises(ValueError, match="render-goals"):
        list(load_goal_shards([tmp_path]))
