"""The originals stage's attempt order: a rejected attempt is retried at its init state."""
from __future__ import annotations

from actvla.originals import attempt, attempt_order, stage_demonstrations
from actvla.recording.staged import STATE_ONLY
from actvla.sim.suites import load_suite
from actvla.trajectories import load_trajectory
from schemas.config import AttemptOutcome, OriginalsConfig
from schemas.episode import Verdict


def run_order(n_init, tries, outcomes):
    order, ks, ok = attempt_order(n_init, tries), [], None
    for ok_next in outcomes:
        ks.append(order.send(ok))
        ok = ok_next
    return ks


def test_a_rejected_attempt_is_retried_at_its_init_state_up_to_tries():
    # init 0: rejected twice, then accepted; init 1 accepted; init 2 rejected `tries` times: move on
    ks = run_order(4, 3, [False, False, True, True, False, False, False, True, True])
    assert ks == [0, 4, 8, 1, 2, 6, 10, 3, 12]  # the r-th attempt at state i is i + 4r, and states cycle
    assert run_order(4, 1, [False, True, True]) == [0, 1, 2]  # one try: the next state at once
    assert run_order(None, 3, [False, False, True]) == [0, 1, 2]  # sampled scenes: each attempt its own


def test_known_outcomes_steer_the_order_and_the_retry_runs_at_the_same_state(tmp_path):
    task = load_suite("libero_goal").task("put the cream cheese in the bowl")
    cfg = OriginalsConfig(workspace=tmp_path, suite="libero_goal", tasks=(task.instruction,), episodes=1,
                          tries_per_init=2, placements="shipped", recording=STATE_ONLY)
    n_init = 50
    first = attempt(cfg, task, 0, n_init, "shipped")
    paths = stage_demonstrations(cfg, task, [AttemptOutcome(episode_uid=first[0], accepted=False)], progress=False)
    assert len(paths) == 1
    uid, traj, _ = load_trajectory(paths[0])
    assert (uid, traj.seed, traj.init_state_id) == attempt(cfg, task, n_init, n_init, "shipped") and traj.init_state_id == 0
    assert stage_demonstrations(cfg, task, [AttemptOutcome(episode_uid=uid, accepted=True)], progress=False) == []


def test_sampled_placements_leave_the_shipped_states_to_evaluation(tmp_path):
    task = load_suite("libero_goal").task("put the bowl on the plate")
    cfg = OriginalsConfig(workspace=tmp_path, suite="libero_goal", tasks=(task.instruction,), episodes=1,
                          placements="sampled", recording=STATE_ONLY)
    paths = stage_demonstrations(cfg, task, [], progress=False)
    uid, traj, _ = load_trajectory(paths[-1])
    assert traj.init_state_id == -1 and (uid, traj.seed) == attempt(cfg, task, len(paths) - 1, None, "sampled")[:2]
    shipped = attempt(cfg.model_copy(update={"placements": "shipped"}), task, 0, 50, "shipped")[0]
    assert uid != shipped  # a sampled scene is another episode than shipped state 0
    assert traj.verdict == Verdict.ACCEPTED, traj.reason
