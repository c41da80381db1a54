"""The frame replay: each frame stored once, stacks rebuilt at sampling exactly as the family
showed them (episode starts, sticky frames, wrap-around), never from overwritten frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from hipjax import replay as replay_lib
from hipjax.types import Transition


def _dense_and_frames(obs_spec, t, capacity, episode_length):
    dense = replay_lib.init(t, capacity, jax.ShapeDtypeStruct(obs_spec.shape, jnp.float32), 1)
    frames = replay_lib.init(t, capacity, obs_spec, 1, episode_length=episode_length)
    return dense, frames


def _all_slots(replay):
    store = replay.frames
    obs = replay_lib._stacks(store, store.newest, store.depth)
    nxt = replay_lib._stacks(store, store.newest + 1, jnp.minimum(store.depth + 1, store.stack - 1))
    return np.asarray(obs), np.asarray(nxt)


@pytest.mark.slow
def test_stacks_rebuilt_from_a_real_pixel_rollout():
    """Cartpole frames with sticky observations and short episodes, the buffer wrapped twice:
    every slot's rebuilt obs and next_obs equal what the family showed, bit for bit."""
    fam = envs.make("cartpole_swingup_v0", obs="pixels", image_size=12, frame_stack=3, episode_length=4,
                    sticky_p=0.5, action_repeat=1)
    members = (0, 3, 7)
    model, _ = fam.members_model(members)
    state = jax.jit(lambda k: fam.reset_members(model, k, members))(jax.random.PRNGKey(0))   # eagerly: 100s of compiles
    dense, frames = _dense_and_frames(fam.obs_spec, 3, 10, fam.episode_length)
    add_dense, add_frames = jax.jit(replay_lib.add), jax.jit(replay_lib.add)
    step = jax.jit(lambda s, a: fam.step_members(model, s, a, auto_reset=False))
    reset = jax.jit(lambda s: fam.reset_ended(model, s))
    key = jax.random.PRNGKey(1)
    for _ in range(23):
        key, k = jax.random.split(key)
        action = jax.random.uniform(k, (3, fam.action_size), minval=-1, maxval=1)
        stepped = step(state, action)
        tr = Transition(obs=state.obs, action=action[:, :1], reward=stepped.reward, next_obs=stepped.next_obs,
                        terminated=stepped.terminated.astype(jnp.float32),
                        truncated=stepped.truncated.astype(jnp.float32), member=stepped.member)
        dense = add_dense(dense, tr.replace(obs=tr.obs.astype(jnp.float32), next_obs=tr.next_obs.astype(jnp.float32)))
        frames = add_frames(frames, tr, state.t)
        state = reset(stepped)
    obs, nxt = _all_slots(frames)
    np.testing.assert_array_equal(obs, np.asarray(dense.data.obs).astype(np.uint8))
    np.testing.assert_array_equal(nxt, np.asarray(dense.data.next_obs).astype(np.uint8))
    # One frame per step plus the reset frames, not 2 x 3 per transition.
    assert frames.frames.frames.shape[1] == replay_lib.frame_capacity(10, 4, 3)
    batch = jax.jit(replay_lib.sample, static_argnums=2)(frames, jax.random.PRNGKey(2), 64)
    assert batch.obs.shape == (3, 64, 12, 12, 9) and batch.obs.dtype == jnp.uint8
    for row, m in enumerate(members):
        assert np.all(np.asarray(batch.member[row]) == m)
        rewards = np.asarray(dense.data.reward[row])
        assert len(np.unique(rewards)) == 10                  # the reward names the slot
        slots = [int(np.flatnonzero(rewards == r)[0]) for r in np.asarray(batch.reward[row])]
        assert len(set(slots)) == 10                          # every filled slot is drawn
        np.testing.assert_array_equal(batch.obs[row], obs[row, slots])
        np.testing.assert_array_equal(batch.next_obs[row], nxt[row, slots])


def test_oldest_transitions_are_not_drawn_once_their_frames_are_overwritten():
    """Episodes of one or two steps (failed physics) start more often than the frame ring was
    sized for (episode_length 10): draws come only from slots whose frames are all present."""
    spec = jax.ShapeDtypeStruct((2, 2, 6), jnp.uint8)
    capacity = 20
    frames = replay_lib.init(1, capacity, spec, 1, episode_length=10)
    value, rng = 1, np.random.default_rng(0)
    truth = []                 # per slot (obs stack values, next stack values), in write order
    seen = None
    for i in range(60):
        t = 0 if seen is None else seen[1]
        if t == 0:
            obs_vals, value = (value, value), value + 1
        else:
            obs_vals = seen[0]
        next_vals = (obs_vals[1], value)
        value = (value + 1) % 250 + 1
        mk = lambda vs: jnp.concatenate([jnp.full((1, 2, 2, 3), v, jnp.uint8) for v in vs], -1)
        tr = Transition(obs=mk(obs_vals), action=jnp.zeros((1, 1)), reward=jnp.full((1,), float(i)),
                        next_obs=mk(next_vals), terminated=jnp.zeros((1,)), truncated=jnp.zeros((1,)),
                        member=jnp.zeros((1,), jnp.int32))
        frames = replay_lib.add(frames, tr, jnp.asarray([t]))
        truth.append((obs_vals, next_vals))
        done = rng.random() < 0.6
        seen = None if done else (next_vals, t + 1)
    batch = replay_lib.sample(frames, jax.random.PRNGKey(0), 400)
    rewards = np.asarray(batch.reward[0]).astype(int)
    assert rewards.min() >= 60 - capacity
    assert rewards.min() > 60 - capacity                      # some of the oldest slots lost their frames
    for r, o, n in zip(rewards, np.asarray(batch.obs[0]), np.asarray(batch.next_obs[0])):
        assert tuple(o[0, 0, ::3]) == truth[r][0] and tuple(n[0, 0, ::3]) == truth[r][1]


def test_frame_replay_refuses_what_it_cannot_store():
    spec = jax.ShapeDtypeStruct((8, 8, 9), jnp.uint8)
    with pytest.raises(ValueError, match="episode_length"):
        replay_lib.init(1, 4, spec, 1)
    with pytest.raises(ValueError, match="obs='pixels'"):
        replay_lib.init(1, 4, {"pixels": spec, "state": jax.ShapeDtypeStruct((3,), jnp.float32)}, 1)
    r = replay_lib.init(1, 4, spec, 1, episode_length=5)
    tr = Transition(obs=jnp.zeros((1, 8, 8, 9), jnp.uint8), action=jnp.zeros((1, 1)), reward=jnp.zeros((1,)),
                    next_obs=jnp.zeros((1, 8, 8, 9), jnp.uint8), terminated=jnp.zeros((1,)),
                    truncated=jnp.zeros((1,)), member=jnp.zeros((1,), jnp.int32))
    with pytest.raises(ValueError, match="episode_step"):
        replay_lib.add(r, tr)
