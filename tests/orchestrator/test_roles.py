"""orchestrator.roles: one way to build a planner's services, over HTTP or in process."""

from __future__ import annotations

import threading

import pytest

from orchestrator.clients import HttpDynamicsClient, HttpPolicyClient, HttpSimClient, ServiceError
from orchestrator.roles import Roles, RoleSources, RoleUnavailable
from services.common.schemas import ProposeRequest, TaskSpec
from services.sim_worker.simulator import Simulator
from services.vlm_server.service import LocalPolicy
from tests.fixtures import save_tiny_vlm


def test_urls_give_http_clients_and_no_urls_the_in_process_objects() -> None:
    roles = Roles(RoleSources(sim_urls=("http://127.0.0.1:1",), vlm_urls=("http://127.0.0.1:2",),
                              dynamics_urls=("http://127.0.0.1:3",)))
    assert isinstance(roles.sim(), HttpSimClient) and isinstance(roles.policy(), HttpPolicyClient)
    assert isinstance(roles.dynamics(), HttpDynamicsClient)
    assert roles.sim() is roles.sim()  # one client per role, shared by the episode threads
    roles.close()
    local = Roles(RoleSources(sim_cache_size=2, sim_image_size=32))
    try:
        sim = local.sim()
        assert isinstance(sim, Simulator) and local.sim() is sim
        reset = sim.reset(TaskSpec(seed=3), 0)
        assert (reset.image.width, reset.image.height) == (32, 32)  # the sources' default frame side
    finally:
        local.close()


def test_a_role_neither_served_nor_allowed_in_process_says_what_is_missing() -> None:
    roles = Roles(RoleSources(sim_urls=("http://127.0.0.1:1",), in_process=frozenset()))
    assert roles.available("sim") and not roles.available("dynamics")
    with pytest.raises(RoleUnavailable, match="expected dynamics_server URL"):
        roles.dynamics()
    with pytest.raises(ValueError, match="in_process names roles among sim, policy, dynamics, got \\['gpu'\\]"):
        RoleSources(in_process=frozenset({"gpu"}))


def test_the_sim_client_sends_the_call_options_token(live_server) -> None:
    from services.common.settings import SimWorkerSettings
    from services.sim_worker.app import create_sim_app

    url = live_server(create_sim_app(SimWorkerSettings(port=0, auth_token="s3cret")))
    without = Roles(RoleSources(sim_urls=(url,), call_options={"retries": 0}))
    with pytest.raises(ServiceError) as refused:
        without.sim().reset(TaskSpec(seed=3), 0, (32, 32))
    assert refused.value.status == 401
    with_token = Roles(RoleSources(sim_urls=(url,), call_options={"retries": 0, "token": "s3cret"}))
    assert with_token.sim().reset(TaskSpec(seed=3), 0, (32, 32)).state
    without.close()
    with_token.close()


def test_an_in_process_policy_loads_once_per_checkpoint_and_version(tmp_path) -> None:
    first, second = save_tiny_vlm(tmp_path / "a", "tiny-a"), save_tiny_vlm(tmp_path / "b", "tiny-b", seed=1)
    roles = Roles(RoleSources(checkpoint=str(first), torch_threads=1))
    loaded: list[LocalPolicy] = []
    threads = [threading.Thread(target=lambda: loaded.append(roles.policy())) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len({id(p) for p in loaded}) == 1  # four threads asked at once: loaded once
    assert roles.policy(str(first)) is loaded[0]
    other = roles.policy(str(second))
    assert other is not loaded[0] and roles.policy(str(second)) is other
    reloaded = roles.policy(str(second), version="next")  # the same path with new weights: loaded again
    assert reloaded is not other
    roles.close()


def test_objects_given_are_used_as_they_are_and_not_closed() -> None:
    class Given:
        closed = False

        def close(self) -> None:
            self.closed = True

    sim, policy = Given(), Given()
    roles = Roles(RoleSources(in_process=frozenset()), sim=sim, policy=policy)
    assert roles.sim() is sim and roles.policy() is policy and roles.available("policy")
    deps = roles.planner_roles({"policy"})
    assert deps == {"sim": None, "policy": policy, "dynamics": None}  # only what the planner needs
    roles.close()
    assert not sim.closed and not policy.closed


def test_close_closes_what_it_built() -> None:
    roles = Roles(RoleSources(vlm_urls=("http://127.0.0.1:9",), call_options={"retries": 0, "timeout": 1.0}))
    client = roles.policy()
    roles.close()
    with pytest.raises(RuntimeError, match="closed"):  # httpx refuses a closed client
        client.propose(ProposeRequest.model_construct(goal_image=None, image=None, history=[], colors=["red"]))
