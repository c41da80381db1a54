"""The pixel agents: convolutions against XLA's own (gradients, the transposed convolution as
the adjoint of the strided one), the encoder and decoder shapes of the original, and every
algorithm traced on frames."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import hipjax
from hipjax import algorithms, conv, losses, networks
from hipjax import replay as replay_lib
from hipjax.agents import sac
from hipjax.config import ALGOS, ConfigError
from hipjax.program import Program

# Every algorithm but the meta-RL ones, which are the paper's state setting (refused on pixels).
PIXEL_ALGOS = tuple(a for a in ALGOS if not algorithms.REGISTRY[a].state_only)


@pytest.mark.parametrize("shape,stride", [((3, 17, 16, 9), 2), ((2, 12, 13, 32), 1), ((1, 8, 8, 3), 2)])
def test_patches_gradient_matches_xla(shape, stride):
    kx, kk, kg = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(kx, shape)
    kernel = jax.random.normal(kk, (3, 3, shape[-1], 5))
    out = conv.conv2d(x, kernel, stride, "lax")
    g = jax.random.normal(kg, out.shape)
    grads = {impl: jax.vjp(lambda x, k: conv.conv2d(x, k, stride, impl), x, kernel)[1](g)
             for impl in conv.GRADIENTS}
    np.testing.assert_array_equal(conv.conv2d(x, kernel, stride, "patches"), out)   # same forward pass
    for got, want in zip(grads["patches"], grads["lax"]):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * float(jnp.abs(want).max()))


@pytest.mark.parametrize("side,stride", [(9, 2), (10, 2), (7, 1)])
def test_upsampled_convolution_is_the_adjoint_of_the_strided_one(side, stride):
    """conv(upsample_input(y), K) is the transposed convolution: the VJP of x -> conv(x, K', s)
    with K' the kernel flipped and its channels swapped (what ConvTranspose2d computes)."""
    kx, kk, ky = jax.random.split(jax.random.PRNGKey(1), 3)
    x = jax.random.normal(kx, (2, side, side, 4))
    kernel = jax.random.normal(kk, (3, 3, 6, 4))                        # y's 6 channels -> x's 4
    strided = lambda x: conv.conv2d(x, jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2), stride, "lax")
    y = jax.random.normal(ky, strided(x).shape)
    rest = side - ((y.shape[1] - 1) * stride + 3)                       # output_padding
    upsampled = conv.conv2d(conv.upsample_input(y, 3, stride, rest), kernel, 1, "lax")
    np.testing.assert_allclose(upsampled, jax.vjp(strided, x)[1](y)[0], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("size", [84, 64, 65])
def test_encoder_and_decoder_are_the_originals(size):
    # Shapes and parameter counts only, traced with eval_shape (run eagerly, each network was ~100 op
    # compiles). These sizes are not run; a 2-layer encoder on 16-pixel frames runs in the compiled
    # pixel chunk below.
    encoder = networks.PixelEncoder(filters=32, layers=4, latent_dim=50)
    obs = jax.ShapeDtypeStruct((2, 5, size, size, 9), jnp.uint8)
    params = jax.eval_shape(encoder.init, jax.random.PRNGKey(0), obs)
    assert jax.eval_shape(encoder.apply, params, obs).shape == (2, 5, 50)
    side = networks.conv_output_side(size, 4)
    assert side == {84: 35, 64: 25, 65: 26}[size]                     # 84 -> 41 -> 39 -> 37 -> 35
    count = sum(math.prod(x.shape) for x in jax.tree.leaves(params))
    assert count == (9 * 9 * 32 + 32) + 3 * (9 * 32 * 32 + 32) + (32 * side * side * 50 + 50) + 2 * 50
    decoder = networks.PixelDecoder(filters=32, layers=4, image_size=size, channels=9)
    z = jax.ShapeDtypeStruct((3, 50), jnp.float32)
    out = jax.eval_shape(lambda k, z: decoder.apply(decoder.init(k, z), z), jax.random.PRNGKey(1), z)
    assert out.shape == (3, size, size, 9)


def test_reconstruction_target_is_five_bit_dequantised():
    frames = jnp.arange(256, dtype=jnp.uint8).reshape(1, 16, 16, 1)
    target = losses.dequantised_frames(jax.random.PRNGKey(0), frames)
    low = np.floor(np.arange(256) / 8) / 32 - 0.5
    got = np.asarray(target).reshape(-1)
    assert np.all(got >= low) and np.all(got < low + 1 / 32)


@pytest.fixture(scope="module")
def pixel_family():
    return envs.make("cartpole_swingup_v0", obs="pixels", image_size=16)


def _pixel_config(algo, **overrides):
    base = dict(seeds=2, steps=4, chunk_steps=4, eval_every=4, checkpoint_every=4, warmup_steps=2, batch_size=4,
                replay_capacity=16, eval_episodes=1, **{"env.name": "cartpole_swingup_v0", "env.obs": "pixels",
                                                        "env.image_size": 16, "sac.conv_layers": 2})
    return hipjax.replace(hipjax.Config(), algo=algo, **{**base, **overrides})


def test_every_algorithm_traces_on_pixels(pixel_family):
    for algo in PIXEL_ALGOS:
        program = Program(_pixel_config(algo), pixel_family)
        state = jax.eval_shape(program._init, jax.random.PRNGKey(0))
        frames = state.seeds.replay.frames
        assert state.seeds.replay.data.obs is None and frames.frames.dtype == jnp.uint8, algo
        assert frames.frames.shape[-3:] == (16, 16, 3), algo                # single frames
        after, summary = jax.eval_shape(program._train_chunk, state)
        assert jax.tree.structure(after) == jax.tree.structure(state), algo
        assert summary["finite"].shape == (2,), algo
        assert jax.eval_shape(program._evaluate, state)["returns"].shape == (2, 8), algo
        encoder = (state.seeds.agent.tasks if algo == "distral" else
                   getattr(state.seeds.agent, "sac", state.seeds.agent)).encoder_params
        assert "conv_0" in encoder["params"], algo                          # the conv encoder
        if algo in ("hipbmdp", "hipbmdp_nobisim", "deepmdp"):
            assert "deconv_1" in state.seeds.agent.decoder_params["params"], algo


def test_pixel_configs_refused_by_name():
    with pytest.raises(ConfigError, match=r"sac\.encoder"):
        _pixel_config("sac", **{"sac.encoder": "mlp"})
    with pytest.raises(ConfigError, match=r"sac\.encoder"):
        _pixel_config("sac", **{"sac.encoder": "none"})
    with pytest.raises(ConfigError, match=r"sac\.conv_layers"):
        _pixel_config("sac", **{"sac.conv_layers": 5})
    with pytest.raises(ConfigError, match=r"pixels\+state"):
        _pixel_config("sac", **{"env.obs": "pixels+state"})
    with pytest.raises(ConfigError, match=r"sac\.encoder"):
        hipjax.replace(hipjax.Config(), **{"sac.encoder": "conv"})
    assert sac.encoder_kind(hipjax.SACConfig(), jnp.uint8) == "conv"
    assert sac.encoder_kind(hipjax.SACConfig(), jnp.float32) == "mlp"


@pytest.mark.slow
def test_a_compiled_pixel_chunk_stores_and_rebuilds_what_the_agent_saw():
    """One compiled SAC chunk on 16-pixel frames, episodes of 7 steps (resets inside the chunk):
    the replay rebuilds each member's last next_obs stack exactly, and the losses are finite."""
    program = Program(_pixel_config("sac", steps=20, chunk_steps=20, eval_every=20, checkpoint_every=20,
                                    warmup_steps=5, seeds=1, **{"env.episode_length": 7}),
                      envs.make("cartpole_swingup_v0", obs="pixels", image_size=16, episode_length=7,
                                action_repeat=2))
    state = program.init(jax.random.PRNGKey(0))
    state, summary = program.train_chunk(state)
    assert bool(summary["finite"][0]) and float(summary["updates"][0]) == 15
    assert np.isfinite(float(summary["critic_loss"][0]))
    seed = jax.tree.map(lambda x: x[0], state.seeds)
    replay, store = seed.replay, seed.replay.frames
    newest = jax.lax.dynamic_index_in_dim(store.newest, replay.index - 1, 1)
    depth = jax.lax.dynamic_index_in_dim(store.depth, replay.index - 1, 1)
    rebuilt = replay_lib._stacks(store, newest + 1, jnp.minimum(depth + 1, store.stack - 1))[:, 0]
    np.testing.assert_array_equal(rebuilt, seed.env.next_obs)
    assert int(np.asarray(store.written).min()) == 20 + 20 // 7 + 1     # a frame per step, one per reset


def test_reconstruction_loss_is_the_decoded_prediction_against_the_dequantised_next_stack():
    from hipjax import algorithms
    from hipjax.agents.hipbmdp import HiPBMDP
    from hipjax.types import Transition

    cfg = algorithms.resolved(_pixel_config("deepmdp"))
    spec = jax.ShapeDtypeStruct((16, 16, 9), jnp.uint8)
    model = HiPBMDP(cfg, spec, 1, (1, 2, 5, 6))
    agent = jax.jit(model.init)(jax.random.PRNGKey(0))    # jitted, here and below: eagerly, 100s of op compiles
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    frames = lambda key: jax.random.randint(key, (2, 3, 16, 16, 9), 0, 256).astype(jnp.uint8)
    batch = Transition(obs=frames(k[0]), action=jnp.zeros((2, 3, 1)), reward=jnp.ones((2, 3)), next_obs=frames(k[1]),
                       terminated=jnp.zeros((2, 3)), truncated=jnp.zeros((2, 3)),
                       member=jnp.broadcast_to(jnp.array([[1], [2]], jnp.int32), (2, 3)))
    params = model.model_params(agent)
    total, metrics = jax.jit(model.fit_losses)(params, batch, k[2])

    @jax.jit
    def by_hand(params, batch, key):
        z = sac.encode(cfg.sac, params["encoder"], batch.obs)
        predicted, _ = model.dynamics.apply(params["dynamics"], z, batch.action, jnp.zeros((2, 3, 0)))
        return jnp.mean((model.decoder.apply(params["decoder"], predicted)
                         - losses.dequantised_frames(key, batch.next_obs)) ** 2)
    want = by_hand(params, batch, k[2])
    np.testing.assert_allclose(metrics["reconstruction_loss"], want, rtol=1e-5)
    np.testing.assert_allclose(total, metrics["model_loss"] + metrics["reward_loss"] + want, rtol=1e-5)


def test_pixel_replay_memory_is_one_frame_per_step(pixel_family):
    """The summary's bytes per member: a frame per transition (plus a reset frame per episode)
    and the per-slot fields, not 2 x 3 frames per transition; too much for the memory is
    refused with the capacity that fits."""
    from hipjax import trainer

    cfg = _pixel_config("sac", replay_capacity=1000, batch_size=4)
    program = Program(cfg, pixel_family)
    memory = trainer.memory_check(program, jax.random.PRNGKey(0))
    frames = replay_lib.frame_capacity(1000, pixel_family.episode_length, 3) * 16 * 16 * 3
    per_slot = 4 * (1 + 1 + 1 + 1 + 1 + 1 + pixel_family.action_size)   # newest, depth, reward, flags, member, action
    assert memory["replay_bytes_per_member"] == frames + 1000 * per_slot + 4
    with pytest.raises(ConfigError, match=r"lower --replay_capacity to at most \d+"):
        trainer.memory_check(program, jax.random.PRNGKey(0), available=memory["state_bytes"])
