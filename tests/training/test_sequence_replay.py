"""Sequence replay: windows never span episodes, padding and masks, validation, resume."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from training_synth import filled_replay, make_episode

from training.replay import SequenceReplay


def _episode_and_step(obs0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.floor(obs0 / 1000.0), np.mod(obs0, 1000.0)


def test_windows_never_span_two_episodes_and_are_consecutive():
    rep = filled_replay(window=15, num_streams=3, episodes=4, steps=23)
    batch = rep.sample(2000)
    ep, step = _episode_and_step(batch.obs[..., 0])
    for i in range(batch.num_windows):
        n = int(batch.state_valid[i].sum())
        assert n == int(batch.valid[i].sum()) + 1
        assert np.all(ep[i, :n] == ep[i, 0])
        np.testing.assert_array_equal(step[i, :n], step[i, 0] + np.arange(n))
        # padded states repeat the bootstrap state
        assert np.all(batch.obs[i, n:] == batch.obs[i, n - 1])


def test_episode_end_stops_the_window_and_bootstrap_state_is_next_obs():
    rng = np.random.default_rng(0)
    rep = SequenceReplay(1, 1000, window_steps=6, seed=1)
    a = make_episode(rng, 4, "terminal", episode_id=1)
    b = make_episode(rng, 5, "truncated", episode_id=2)
    rep.add_trajectory(0, a)
    rep.add_trajectory(0, b)
    batch = rep.sample(500)
    seen_starts = set()
    for i in range(batch.num_windows):
        ep, step = _episode_and_step(batch.obs[i, 0, 0])
        seen_starts.add((ep, step))
        steps = 4 if ep == 1 else 5
        length = int(batch.valid[i].sum())
        assert length == min(6, steps - step)
        last = length - 1
        if ep == 1:
            assert batch.terminal[i, last] == 1 and batch.truncated[i, last] == 0
        else:
            assert batch.terminal[i, last] == 0 and batch.truncated[i, last] == 1
        assert batch.terminal[i, :last].sum() == 0 and batch.truncated[i, :last].sum() == 0
        # the bootstrap state is the episode's own final observation, not the next reset
        assert _episode_and_step(batch.obs[i, length, 0]) == (ep, step + length)
        assert np.all(batch.valid[i, length:] == 0)
        assert np.all(batch.reward[i, length:] == 0)
        assert np.all(batch.gear_cmd[i, length:] == 1)
    assert len(seen_starts) == 9  # every stored transition is a possible start
    assert rep.episodes_terminated == 1 and rep.episodes_truncated == 1


def test_windows_stop_at_the_newest_transition_of_an_open_episode():
    rng = np.random.default_rng(0)
    rep = SequenceReplay(1, 1000, window_steps=8, seed=2)
    ep = make_episode(rng, 5, "open", episode_id=0)
    rep.add_trajectory(0, ep)
    batch = rep.sample(200)
    _, step = _episode_and_step(batch.obs[:, 0, 0])
    np.testing.assert_array_equal(batch.valid.sum(1), 5 - step)
    assert batch.terminal.sum() == 0 and batch.truncated.sum() == 0


def test_step_by_step_add_across_streams_equals_trajectories():
    rng = np.random.default_rng(5)
    eps = [make_episode(rng, 12, "truncated", episode_id=s) for s in range(3)]
    a = SequenceReplay(3, 300, window_steps=4, seed=9)
    b = SequenceReplay(3, 300, window_steps=4, seed=9)
    for s, e in enumerate(eps):
        a.add_trajectory(s, e)
    for t in range(12):
        step = {f: np.stack([getattr(e, f)[t] for e in eps]) for f in eps[0].__dataclass_fields__}
        b.add(type(eps[0])(**step))
    sa, sb = a.sample(100), b.sample(100)
    for f in sa.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(sa, f), getattr(sb, f), err_msg=f)


def test_ring_overwrite_keeps_only_the_newest_and_windows_stay_in_order():
    rng = np.random.default_rng(1)
    rep = SequenceReplay(1, 30, window_steps=5, seed=0)
    for e in range(5):
        rep.add_trajectory(0, make_episode(rng, 13, "truncated", episode_id=e))
    assert len(rep) == 30 and rep.transitions_added == 65 and rep.transitions_overwritten == 35
    batch = rep.sample(1000)
    ep, step = _episode_and_step(batch.obs[..., 0])
    # the newest 30 transitions: episode 4 (13), episode 3 (13), the last 4 of episode 2
    starts = set(zip(ep[:, 0].tolist(), step[:, 0].tolist(), strict=True))
    assert starts == {(4.0, s) for s in range(13)} | {(3.0, s) for s in range(13)} | {
        (2.0, s) for s in range(9, 13)
    }
    for i in range(batch.num_windows):
        n = int(batch.state_valid[i].sum())
        np.testing.assert_array_equal(step[i, :n], step[i, 0] + np.arange(n))


def test_bad_input_names_field_and_row():
    rng = np.random.default_rng(0)
    rep = SequenceReplay(1, 100, window_steps=3)
    ep = make_episode(rng, 6, "terminal")
    obs = ep.obs.copy()
    obs[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"'obs' row 4 is not finite"):
        rep.add_trajectory(0, replace(ep, obs=obs))
    cmd = ep.gear_cmd.copy()
    cmd[2] = 7
    with pytest.raises(ValueError, match=r"'gear_cmd' row 2 = 7"):
        rep.add_trajectory(0, replace(ep, gear_cmd=cmd))
    mask = ep.gear_mask.copy()
    mask[1] = [0, 1, 1]
    cmd = ep.gear_cmd.copy()
    cmd[1] = 0
    with pytest.raises(ValueError, match=r"'gear_cmd' row 1 = 0 is forbidden"):
        rep.add_trajectory(0, replace(ep, gear_mask=mask, gear_cmd=cmd))
    with pytest.raises(ValueError, match=r"field 'reward' has shape"):
        rep.add_trajectory(0, replace(ep, reward=ep.reward[:-1]))
    nxt = ep.next_obs.copy()
    nxt[2, 0] += 1.0
    with pytest.raises(ValueError, match=r"row 3 obs != row 2 next_obs"):
        rep.add_trajectory(0, replace(ep, next_obs=nxt))
    assert len(rep) == 0  # nothing half-written
    with pytest.raises(ValueError, match="empty"):
        rep.sample(1)


def test_continuity_across_calls_is_checked():
    rng = np.random.default_rng(0)
    rep = SequenceReplay(1, 100, window_steps=3)
    rep.add_trajectory(0, make_episode(rng, 4, "open", episode_id=0))
    with pytest.raises(ValueError, match="continues an episode"):
        rep.add_trajectory(0, make_episode(rng, 4, "open", episode_id=5))


def test_state_dict_roundtrip_gives_identical_samples():
    rep = filled_replay(window=5)
    clone = SequenceReplay(rep.num_streams, rep.num_streams * rep.capacity_per_stream, 5, seed=77)
    clone.load_state_dict(rep.state_dict())
    a, b = rep.sample(64), clone.sample(64)
    for f in a.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
