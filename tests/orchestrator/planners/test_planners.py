"""The VLM planners against the real simulator: propose, reflect-sim (Algorithm 2)
and MCTS. The policy role is a scripted ``PolicyClient`` here (what the planners do
with answers is under test, not the model); tests/test_end_to_end.py runs them
against the real VLM server."""

from __future__ import annotations

import pytest

from orchestrator.episode import run_episode
from orchestrator.planners import create_planner
from orchestrator.planners.base import Observation, Planner, PlannerDecision, frame_digest
from orchestrator.planners.mcts import Edge, Node, SearchTree
from orchestrator.planners.vlm import situation_key, top_candidates
from services.common.actions import legal_actions
from services.common.schemas import ActionCandidate, PerceiveRequest, PolicyResponse, TaskSpec
from services.sim_worker.simulator import Simulator
from tests.orchestrator.scripted import PerceivingPolicy, ScriptedPolicy

TASK = TaskSpec(seed=1000005)


@pytest.fixture(scope="module")
def sim():
    simulator = Simulator(cache_size=2)
    yield simulator
    simulator.close()


def observation(sim, reset, state=None, image=None, history=()):
    return Observation(TASK, 0, state or reset.state, reset.goal_image, image or reset.image, list(history),
                       reset.colors, len(history))


def expert_choice(sim):
    """A policy that knows the expert's answer (through the state behind each image)."""
    by_image: dict[str, str] = {}

    def remember(state: str, image) -> None:
        by_image[image.data] = sim.expert(TASK, state).action

    return by_image, remember


def test_propose_executes_the_policy_answer_and_records_its_version(sim):
    policy = ScriptedPolicy(lambda req: "pick up " + req.colors[0])
    planner = create_planner("propose", policy=policy, sim=sim)
    reset = sim.reset(TASK, 0)
    decision = planner.act(observation(sim, reset))
    assert decision.action == f"pick up {reset.colors[0]}"
    assert decision.model_versions == {"vlm": "scripted"} and decision.proposed is None and "vlm" in decision.timings


def test_reflect_sim_imagines_h_steps_on_a_fork_and_reflects_on_the_last_image(sim):
    reset = sim.reset(TASK, 0)
    expert_plan, state = [], reset.state
    for _ in range(3):
        action = sim.expert(TASK, state).action
        expert_plan.append(action)
        state = sim.step(TASK, state, action).state
    future = sim.rollout(TASK, reset.state, expert_plan).image
    policy = ScriptedPolicy(lambda req: expert_plan[len(policy.proposals) - 1],
                            revise=lambda req: "put down " + req.colors[0])
    planner = create_planner("reflect-sim", policy=policy, sim=sim, horizon=3)
    decision = planner.act(observation(sim, reset))

    assert decision.plan == expert_plan
    assert [p.history for p in policy.proposals] == [[], expert_plan[:1], expert_plan[:2]]
    assert policy.proposals[0].image == reset.image and policy.proposals[1].image != reset.image
    (reflection,) = policy.reflections
    assert reflection.image == reset.image and reflection.future_image == future == decision.future_image
    assert reflection.plan == expert_plan
    # reflection changed the action: the first proposal is kept beside it
    assert decision.action == "put down " + reset.colors[0] and decision.proposed == expert_plan[0]
    assert {"vlm", "imagination"} <= decision.timings.keys()
    # imagination forks: the real episode state is untouched
    assert sim.expert(TASK, reset.state).action == expert_plan[0]


def test_reflect_sim_stops_imagining_at_done():
    policy = ScriptedPolicy(lambda req: "done")
    sim = Simulator(cache_size=1)
    try:
        reset = sim.reset(TASK, 0)
        decision = create_planner("reflect-sim", policy=policy, sim=sim, horizon=5).act(observation(sim, reset))
    finally:
        sim.close()
    assert decision.plan == ["done"] and len(policy.proposals) == 1 and decision.action == "done"


def test_a_second_reflection_round_imagines_and_judges_the_revised_plan(sim):
    reset = sim.reset(TASK, 0)
    first, second = (f"pick up {c}" for c in reset.colors[:2])
    policy = ScriptedPolicy(lambda req: first, revise=lambda req: second if req.plan[0] == first else req.plan[0])
    decision = create_planner("reflect-sim", policy=policy, sim=sim, horizon=2, reflect_rounds=3).act(
        observation(sim, reset))

    # round 1 revises the proposal; round 2 keeps the revised plan's first action, so no round 3
    assert [r.plan[0] for r in policy.reflections] == [first, second]
    assert decision.reflections == 2 and decision.action == second and decision.proposed == first
    # the revised plan starts with the revision and goes on with proposals on its imagined images
    assert decision.plan == [second, first] == policy.reflections[1].plan
    assert policy.reflections[1].future_image == sim.rollout(TASK, reset.state, decision.plan).image
    assert decision.future_image == policy.reflections[1].future_image


def test_reflection_rounds_stop_at_an_action_already_judged_and_at_their_limit(sim):
    reset = sim.reset(TASK, 0)
    first, second = (f"pick up {c}" for c in reset.colors[:2])
    swap = {first: second, second: first}
    for rounds, reflections, action in ((1, 1, second), (2, 2, first), (5, 2, first)):
        policy = ScriptedPolicy(lambda req: first, revise=lambda req: swap[req.plan[0]])
        decision = create_planner("reflect-sim", policy=policy, sim=sim, horizon=1, reflect_rounds=rounds).act(
            observation(sim, reset))
        assert (decision.reflections, decision.action) == (reflections, action), rounds
        assert decision.proposed == (None if action == first else first)
    with pytest.raises(ValueError, match="reflection rounds must be at least 1, got 0"):
        create_planner("reflect-sim", policy=policy, sim=sim, reflect_rounds=0)


def test_search_tree_bookkeeping():
    tree = SearchTree(c_explore=0.5, root=Node("s", None, [], edges=[Edge("a"), Edge("b"), Edge("c")]))
    assert tree.select(tree.root).action == "a"  # all unvisited: the VLM's first candidate
    tree.backup([tree.root.edges[0]], 0.2)
    assert tree.select(tree.root).action == "b"  # U of an unvisited edge beats a visited one's Q + U
    tree.backup([tree.root.edges[1]], 0.9)
    tree.backup([tree.root.edges[2]], 0.5)
    a, b, c = tree.root.edges
    assert (a.n, a.q, b.q, c.q) == (1, 0.2, 0.9, 0.5)
    assert tree.best_action() == "b"
    # every edge visited once: equal U, so the largest Q wins
    assert tree.select(tree.root).action == "b"


def test_mcts_finds_the_expert_action_the_vlm_ranks_low(sim):
    """The VLM ranks a wrong action first; the expert value makes the search pick
    the right one anyway (and every root candidate gets visits)."""
    reset = sim.reset(TASK, 0)
    right = sim.expert(TASK, reset.state).action
    wrong = next(a for a in legal_actions(reset.colors) if a.startswith("insert"))
    policy = ScriptedPolicy(lambda req: wrong)
    planner = create_planner("mcts", policy=policy, sim=sim, iterations=12)
    top5 = ([wrong] + [a for a in legal_actions(reset.colors) if a != wrong])[:5]
    assert right in top5[1:]  # the search has the right action to find, but not first
    decision = planner.act(observation(sim, reset))
    assert decision.action == right
    assert policy.proposals[0].top_k == 5
    assert {"vlm", "search"} <= decision.timings.keys()


def test_mcts_rejects_an_unknown_value_estimator(sim):
    with pytest.raises(ValueError, match="registered: expert, rollout"):
        create_planner("mcts", policy=ScriptedPolicy(lambda r: "done"), sim=sim, value="oracle")


def test_episode_records_proposals_plans_and_imagined_frames(sim, tmp_path):
    from orchestrator.episode import DirectoryFrames

    policy = ScriptedPolicy(lambda req: "pick up " + req.colors[-1], revise=lambda req: "pick up " + req.colors[0])
    planner = create_planner("reflect-sim", policy=policy, sim=sim, horizon=2)
    frames = DirectoryFrames(tmp_path)
    record = run_episode(sim, planner, TASK, 0, max_steps=2, frames=frames)
    first = record.steps[0]
    assert first.action == "pick up " + record.colors[0] and first.proposed == "pick up " + record.colors[-1]
    assert len(first.plan) == 2 and first.imagined
    assert {"sim", "vlm", "imagination"} <= first.timings.keys()
    names = sorted(p.stem for p in tmp_path.glob("*.png"))
    assert names == ["future_000", "future_001", "goal", "obs_000", "obs_001", "obs_002"]
    assert record.to_json()["time_s"]["imagination"] > 0


def test_actions_the_simulator_refused_at_a_state_are_not_asked_again_there(sim):
    # on this board green and red start in the board under other pieces, and the gripper is empty:
    # putting down or picking up either is refused; brown can be picked up
    policy = ScriptedPolicy(lambda req: "put down green")  # then every other legal action, in order
    record = run_episode(sim, create_planner("propose", policy=policy, avoid_refused=True), TASK, 0, max_steps=4)
    assert [s.action for s in record.steps] == ["put down green", "pick up green", "pick up red", "pick up brown"]
    assert [s.executed for s in record.steps] == [False, False, False, True]
    # the refused actions stay in the history the policy sees: they were asked for
    assert policy.proposals[3].history == ["put down green", "pick up green", "pick up red"]

    # the paper's protocol (the default) asks again: the state never changes
    again = run_episode(sim, create_planner("propose", policy=ScriptedPolicy(lambda req: "put down green")),
                        TASK, 0, max_steps=3)
    assert [s.action for s in again.steps] == ["put down green"] * 3


def test_reflect_sim_imagines_past_refused_actions_and_never_executes_one_refused_here(sim):
    reset = sim.reset(TASK, 0)
    policy = ScriptedPolicy(lambda req: "put down green", revise=lambda req: "pick up red")
    planner = create_planner("reflect-sim", policy=policy, sim=sim, horizon=3, avoid_refused=True)
    obs = observation(sim, reset, history=["pick up red"])
    obs.refused = ["pick up red"]
    decision = planner.act(obs)
    # the imagined states after a refusal are the same state: the plan moves on to the next candidates
    # (refused here already: pick up red; then refused in imagination: put down green, pick up green)
    assert decision.plan == ["put down green", "pick up green", "pick up brown"]
    # the reflection's answer was refused at this very state: its best other action is taken
    assert decision.action == "pick up green" and decision.proposed == "put down green"

    paper = create_planner("reflect-sim", policy=ScriptedPolicy(lambda req: "put down green",
                                                                revise=lambda req: "pick up red"),
                           sim=sim, horizon=3)
    decision = paper.act(obs)
    assert decision.plan == ["put down green"] * 3 and decision.action == "pick up red"


def test_reflect_sim_plans_imagines_the_k_best_first_actions_and_takes_what_their_reflections_agree_on(sim):
    reset = sim.reset(TASK, 0)
    order = legal_actions(reset.colors)[:3]  # the scripted proposal ranks the legal actions in their order
    first, second, _ = order
    policy = ScriptedPolicy(lambda req: first, revise=lambda req: second)  # every plan's reflection answers second
    decision = create_planner("reflect-sim-plans", policy=policy, sim=sim, horizon=2).act(observation(sim, reset))

    assert [r.plan[0] for r in policy.reflections] == order  # one plan per first action, best first
    for reflection in policy.reflections:  # each plan is imagined on a fork, from its own first action
        assert reflection.future_image == sim.rollout(TASK, reset.state, reflection.plan).image
        assert reflection.image == reset.image and len(reflection.plan) == 2
    assert decision.action == second and decision.proposed == first and decision.reflections == 3
    chosen = policy.reflections[1]
    assert decision.plan == chosen.plan and decision.future_image == chosen.future_image
    assert {"vlm", "imagination"} <= decision.timings.keys()


def test_reflect_sim_plans_keeps_the_proposal_when_every_plan_is_kept_and_never_executes_a_refused_action(sim):
    reset = sim.reset(TASK, 0)
    policy = ScriptedPolicy(lambda req: "pick up brown", revise=lambda req: "pick up brown")  # all agree
    decision = create_planner("reflect-sim-plans", policy=policy, sim=sim, horizon=1).act(observation(sim, reset))
    assert decision.action == "pick up brown" and decision.proposed is None

    # every reflection answers an action refused at this state: with avoid_refused its scores there are dropped
    policy = ScriptedPolicy(lambda req: "put down green", revise=lambda req: "pick up red")
    obs = observation(sim, reset, history=["pick up red"])
    obs.refused = ["pick up red"]
    planner = create_planner("reflect-sim-plans", policy=policy, sim=sim, horizon=1, avoid_refused=True)
    decision = planner.act(obs)
    assert "pick up red" not in [r.plan[0] for r in policy.reflections]
    assert decision.action != "pick up red" and decision.action in [r.plan[0] for r in policy.reflections]



def test_reflect_sim_kept_takes_the_best_ranked_first_action_its_own_reflection_keeps(sim):
    reset = sim.reset(TASK, 0)
    first, second, third = legal_actions(reset.colors)[:3]
    answers = {first: third, second: second, third: first}  # only the second plan's reflection keeps its start
    policy = ScriptedPolicy(lambda req: first, revise=lambda req: answers[req.plan[0]])
    decision = create_planner("reflect-sim-kept", policy=policy, sim=sim, horizon=1).act(observation(sim, reset))
    assert decision.action == second and decision.proposed == first and decision.reflections == 3
    assert decision.plan == [second]


def test_reflect_sim_unvisited_turns_away_from_an_action_that_leads_back_to_a_frame_seen_before(sim):
    reset = sim.reset(TASK, 0)
    expert = sim.expert(TASK, reset.state).action
    back = sim.step(TASK, reset.state, expert).image  # taken as a frame the episode has already shown
    policy = ScriptedPolicy(lambda req: expert)  # the reflection keeps the proposal
    # the answer's ranking (the scripted one: its best, then the legal actions in order): the first new frame
    ranked = [expert] + [a for a in legal_actions(reset.colors) if a not in (expert, "done")]
    seen = [frame_digest(reset.image), frame_digest(back)]
    new = next(a for a in ranked if frame_digest(sim.step(TASK, reset.state, a).image) not in seen)
    for mode in ("reflect-sim-unvisited", "propose-unvisited"):  # the guard with and without reflection
        planner = create_planner(mode, policy=policy, sim=sim, horizon=1)
        obs = observation(sim, reset)
        obs.visited = list(seen)
        decision = planner.act(obs)
        assert decision.action == new != expert and decision.proposed == expert, mode
        assert decision.timings["imagination"] > 0

        obs.visited = [frame_digest(reset.image)]  # nothing else seen: the chosen action stands
        assert planner.act(obs).action == expert, mode


def test_an_episode_tells_the_planner_every_frame_it_has_shown(sim):
    reset = sim.reset(TASK, 0)
    expert = sim.expert(TASK, reset.state).action
    after = sim.step(TASK, reset.state, expert).image
    actions = iter(["put down green", expert, "put down green"])  # refused, executed, refused
    seen = []

    class Recorder(Planner):
        mode = "recorder"

        def act(self, obs):
            seen.append(list(obs.visited))
            return PlannerDecision(action=next(actions))

    record = run_episode(sim, Recorder(), TASK, 0, max_steps=3)
    assert [s.executed for s in record.steps] == [False, True, False]
    # a refused action shows no new frame; an executed one adds its frame once
    assert seen == [[frame_digest(reset.image)]] * 2 + [[frame_digest(reset.image), frame_digest(after)]]


def test_the_untried_guards_never_repeat_an_action_from_a_situation_it_was_taken_in(sim):
    reset = sim.reset(TASK, 0)
    expert = sim.expert(TASK, reset.state).action
    policy = PerceivingPolicy(sim, TASK, lambda req: expert)  # the reflection keeps the proposal
    policy.remember(reset.state, reset.image)
    situation = situation_key(policy.perceive(PerceiveRequest(image=reset.image, colors=reset.colors)))
    assert situation.count(":") == len(reset.colors)
    ranked = [expert] + [a for a in legal_actions(reset.colors) if a not in (expert, "done")]
    # the next best that moves anything (a refused one shows the same frame: the frame guard skips it)
    new = next(a for a in ranked[1:] if frame_digest(sim.step(TASK, reset.state, a).image) != frame_digest(reset.image))
    for mode in ("reflect-sim-untried", "propose-untried"):
        planner = create_planner(mode, policy=policy, sim=sim, horizon=1)
        obs = observation(sim, reset)
        obs.visited = [frame_digest(reset.image)]
        decision = planner.act(obs)  # nothing tried yet: the chosen action stands, the situation is told
        assert decision.action == expert and decision.situation == situation, mode

        obs.tried = [(situation, expert), ("another situation", new)]
        decision = planner.act(obs)  # tried from here: the next best, though tried in another situation
        assert decision.action == new and decision.proposed == expert, mode
        obs.tried = [("another situation", expert)]
        assert planner.act(obs).action == expert, mode


def test_the_untried_guards_need_a_policy_that_perceives(sim):
    with pytest.raises(ValueError, match="/v1/perceive"):
        create_planner("propose-untried", policy=ScriptedPolicy(lambda req: "done"), sim=sim)


def test_an_episode_tells_the_planner_what_it_did_in_each_situation_it_read(sim):
    reset = sim.reset(TASK, 0)
    expert = sim.expert(TASK, reset.state).action
    actions = iter([("put down green", "s0"), (expert, "s0"), ("put down green", None), ("put down green", "s1")])
    seen = []

    class Recorder(Planner):
        mode = "recorder"

        def act(self, obs):
            seen.append(list(obs.tried))
            action, situation = next(actions)
            return PlannerDecision(action=action, situation=situation)

    record = run_episode(sim, Recorder(), TASK, 0, max_steps=4)
    assert [s.executed for s in record.steps] == [False, True, False, False]
    # only executed steps count, and only with a situation read
    assert seen == [[], [], [("s0", expert)], [("s0", expert)]]


def test_top_candidates_are_the_answers_best_with_their_chances_among_its_candidates():
    import math

    answer = PolicyResponse(action="pick up red", model_version="m", latency_ms=1.0, candidates=[
        ActionCandidate(action=a, logprob=math.log(p)) for a, p in
        (("pick up red", 0.5), ("pick up blue", 0.25), ("insert red", 0.125), ("done", 0.125))])
    top = top_candidates(answer, k=3)
    assert [c["action"] for c in top] == ["pick up red", "pick up blue", "insert red"]
    assert [c["prob"] for c in top] == pytest.approx([0.5, 0.25, 0.125], abs=1e-4)
    assert top_candidates(PolicyResponse(action="done", model_version="m", latency_ms=1.0, candidates=[])) == []


@pytest.mark.parametrize("mode", ["propose", "reflect-sim"])
def test_a_step_record_keeps_the_proposals_and_the_reflections_best_candidates(sim, mode):
    policy = ScriptedPolicy(lambda req: f"pick up {req.colors[0]}")
    record = run_episode(sim, create_planner(mode, policy=policy, sim=sim, horizon=2), TaskSpec(seed=3), 0,
                         max_steps=2)
    step = record.steps[0]
    assert step.candidates and step.candidates[0]["action"] == f"pick up {record.colors[0]}"
    assert 0 < sum(c["prob"] for c in step.candidates) <= 1 + 1e-3
    assert bool(step.reflection_candidates) == (mode == "reflect-sim")
