"""The sweep engine split over worker processes gives the episodes of one process."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from agent_node.learner import BatchedLearner
from agent_node.methods import make_method
from env_server.mnt_core import scenario_config
from launch.sweep.engine import EpisodeResult, SweepEngine
from launch.sweep.backends.processes import ShardedEngine

RESULT_FIELDS = [f.name for f in fields(EpisodeResult)]


def _assert_same(a, b) -> None:
    for field in RESULT_FIELDS:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def test_state_slices_concatenate_back_and_continue_as_the_whole():
    # AdHocTD keeps visit counts (rows referenced by index), the part of the state that needs offsets.
    cfg, method = scenario_config("3a5m"), make_method("adhoc-td", 12)
    whole = SweepEngine(cfg, method, 12, [0, 1, 2])
    for e in range(6):
        whole.run_episode(e)
    state = whole.state_dict()
    assert len(state["visit_rows"]) > 0 and int(state["visit_rows"].max()) >= 3  # rows beyond the first seed
    pieces = [BatchedLearner.slice_state(state, 0, 3), BatchedLearner.slice_state(state, 3, 9)]
    back = BatchedLearner.concat_states(pieces)
    assert back.keys() == state.keys()
    for k in state:
        assert np.array_equal(back[k], state[k]), k
    first, rest = SweepEngine(cfg, method, 12, [0]), SweepEngine(cfg, method, 12, [1, 2])
    first.load_state_dict(pieces[0])
    rest.load_state_dict(pieces[1])
    for e in range(6, 12):
        r, a, b = whole.run_episode(e), first.run_episode(e), rest.run_episode(e)
        _assert_same(r, type(r)(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in RESULT_FIELDS)))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["etl", "kt-hybrid"])
def test_two_workers_give_the_episodes_of_one_process(name):
    cfg, n = scenario_config("3a5m"), 10
    method = make_method(name, n, 4 if name == "kt-hybrid" else None)  # kt-hybrid across its switch
    one = SweepEngine(cfg, method, n, [5, 6, 7])
    with ShardedEngine(cfg, method, n, [5, 6, 7], workers=2) as two:
        assert [s.tolist() for s in two.slices] == [[5, 6], [7]]
        for e in range(n):
            _assert_same(one.run_episode(e), two.run_episode(e))
        state, mine = two.state_dict(), one.state_dict()
        for k in mine:
            assert np.array_equal(state[k], mine[k]), k
        assert int(state["tau"].min()) > 0  # they learned


def test_bad_worker_count_and_a_dead_worker_are_errors():
    cfg, method = scenario_config("3a5m"), make_method("idqn", 4)
    with pytest.raises(ValueError, match="workers must be in 1 .. 2"):
        ShardedEngine(cfg, method, 4, [0, 1], workers=3)
    with ShardedEngine(cfg, method, 4, [0, 1], workers=2) as two:
        two.run_episode(0)
        two._procs[1].kill()
        with pytest.raises(RuntimeError, match="sweep worker kth-sweep-1-1 died"):
            two.run_episode(1)
