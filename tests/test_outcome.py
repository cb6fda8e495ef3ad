"""Failure modes of over-budget episodes: measured in real LIBERO scenes, named in the reason."""
from __future__ import annotations


import numpy as np
import pytest

from actvla.demonstrator import ScriptedDemonstrator
from actvla.sim.env import NOOP_ACTION, LiberoEnv
from actvla.sim.outcome import FailureFacts, FailureMode, classify
from actvla.sim.rollout import rollout
from actvla.sim.scene import Scene
from actvla.sim.suites import load_init_states, load_suite
from schemas.episode import Verdict
from reference_data import REFERENCE_OOD


TASK = "put the cream cheese in the bowl"
CHEESE, BOWL = "cream_cheese_1", "akita_black_bowl_1"


class LiftThen:
    """The scripted demonstrator until the cream cheese is 6 cm up, then `after` (hold or open) for good."""

    def __init__(self, after: np.ndarray):
        self._demo, self._after, self._lifted = ScriptedDemonstrator(), after, False

    def reset(self, env, obs):
        self._demo.reset(env, obs)
        self._scene, self._z0 = Scene(env.inner), Scene(env.inner).pos(CHEESE)[2]

    def act(self, obs):
        self._lifted = self._lifted or self._scene.pos(CHEESE)[2] - self._z0 > 0.06
        return self._after if self._lifted else self._demo.act(obs)


class Still:
    def reset(self, env, obs):
        pass

    def act(self, obs):
        return NOOP_ACTION


def run(controller, budget: int):
    task = load_suite("libero_goal").task(TASK)
    with LiberoEnv(task) as env:
        return rollout(env, controller, seed=0, init_state=load_init_states(task)[0], init_state_id=0, step_budget=budget)


def test_an_idle_policy_never_lifts_the_object():
    traj = run(Still(), 15)
    assert traj.verdict == Verdict.OVER_BUDGET
    assert traj.reason == f"no success within 15 steps; not_lifted: {CHEESE} never lifted"


def test_the_reason_names_objects_by_what_they_are():
    task = load_suite(str(REFERENCE_OOD / "libero_spatial_ood")).task("put the butter on the plate")
    with LiberoEnv(task) as env:  # its butter is called chocolate_pudding_1 in the BDDL
        traj = rollout(env, Still(), seed=0, init_state=None, init_state_id=-1, step_budget=5)
    assert traj.reason == "no success within 5 steps; not_lifted: butter_1 never lifted"


@pytest.mark.parametrize(("after", "mode", "words"), [
    (np.array([0, 0, 0, 0, 0, 0, 1.0]), "held", "still in the gripper"),  # keep the gripper closed, stop moving
    (np.array([0, 0, 0, 0, 0, 0, -1.0]), "released", "let go"),  # open it where the cheese is
])
def test_a_lifted_object_is_held_or_released_at_a_measured_distance(after, mode, words):
    traj = run(LiftThen(after), 120)
    assert traj.verdict == Verdict.OVER_BUDGET
    head, _, detail = traj.reason.partition("; ")
    assert head == "no success within 120 steps"
    assert detail.startswith(f"{mode}: {CHEESE} {words}, ") and detail.endswith(f" cm from {BOWL}")
    cm = int(detail.rsplit(" cm", 1)[0].rsplit(" ", 1)[1])
    assert 3 <= cm <= 40  # lifted off the table, short of the bowl


def test_classify_names_the_mode_and_every_object_lifted():
    facts = dict(obj="cream_cheese_1", target="plate_1", distance_m=0.094)
    assert classify(FailureFacts(lifted=("akita_black_bowl_1",), held=False, **facts)) == (
        FailureMode.WRONG_OBJECT, "lifted akita_black_bowl_1 instead of cream_cheese_1")
    assert classify(FailureFacts(lifted=(), held=False, **facts))[0] == FailureMode.NOT_LIFTED
    assert classify(FailureFacts(lifted=("akita_black_bowl_1", "cream_cheese_1"), held=True, **facts)) == (
        FailureMode.HELD, "cream_cheese_1 still in the gripper, 9 cm from plate_1 (also lifted akita_black_bowl_1)")
    assert classify(FailureFacts(lifted=("cream_cheese_1",), held=False, **facts)) == (
        FailureMode.RELEASED, "cream_cheese_1 let go, 9 cm from plate_1")
