"""The renderer against MuJoCo's own (C MuJoCo through OpenGL) on the same states, and pixel
observations inside the jitted family step."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import render, render_reference

# One family per distinct model XML; together they hold every geometry edit the families make.
FAMILIES = ("walker_run_v1", "cheetah_run_v0", "cartpole_swingup_v0", "finger_spin_v1")
# The geoms each family's parameter changes visibly (cartpole's is a mass: nothing to see).
VARIED_GEOMS = {"walker_run_v1": ("left_foot",), "cheetah_run_v0": ("torso",),
                "finger_spin_v1": ("proximal", "distal", "fingertip")}
SIZE = 32


@pytest.fixture(scope="module")
def family():
    cache = {}

    def get(name, **options):
        key = (name, tuple(sorted(options.items())))
        if key not in cache:
            cache[key] = envs.make(name, **options)
        return cache[key]

    return get


@pytest.mark.parametrize("name", FAMILIES)
def test_frames_agree_with_mujocos_renderer_on_members_a_and_h(family, name):
    rows = render_reference.compare(family(name), size=SIZE)
    for row in rows:
        # The geom seen: at least 97% of pixels (the bar); measured 99.9-100%.
        assert row.agreement >= 0.97, (name, row.member, row.agreement)
        # Depth where both see the same geom: within 2 cm anywhere, 1 mm on average (MuJoCo's
        # depth buffer is quantised; measured <= 6 mm and ~0.1 mm).
        assert row.depth_max <= 0.02 and row.depth_mean <= 1e-3, (name, row.member, row.depth_max, row.depth_mean)
        # Colour: shadows and the floor's reflection are left out; measured 3-10 levels.
        assert row.colour_mean <= 12.0, (name, row.member, row.colour_mean)


@pytest.mark.parametrize("name", sorted(VARIED_GEOMS))
def test_each_member_is_drawn_with_its_own_geometry(family, name):
    """The same state drawn with member A's and member H's model: the varied geoms cover more
    pixels in H (larger foot, longer torso, thicker finger), in hipjax's frame and in MuJoCo's."""
    fam = family(name)
    a, h = fam.mj_models[0], fam.mj_models[7]
    data = render_reference.random_state(a, seed=0)
    ids = [mujoco.mj_name2id(a, mujoco.mjtObj.mjOBJ_GEOM, g) for g in VARIED_GEOMS[name]]
    spec = render.RenderSpec.of(a, height=64, width=64)
    draw = jax.jit(lambda m, d: render.render(spec, m, d).geom)
    pixels = {}
    for label, i, mj_model in (("A", 0, a), ("H", 7, h)):
        model = fam.member_model(i)
        ours = np.asarray(draw(model, mjx.put_data(mj_model, data, impl="jax")))
        _, _, theirs = render_reference.reference_frames(mj_model, data.qpos, height=64, width=64)
        pixels[label] = (np.isin(ours, ids).sum(), np.isin(theirs, ids).sum())
    assert pixels["H"][0] > pixels["A"][0] and pixels["H"][1] > pixels["A"][1], pixels


def test_pixel_observations_are_rendered_inside_the_jitted_step(family):
    """uint8 [members, H, W, 3 * stack]; a reset stacks its first frame; a step pushes one new
    frame, drawn from the physics after the whole action repeat; no host callback in the step."""
    fam = family("cartpole_swingup_v0", obs="pixels", image_size=16, action_repeat=2)
    assert fam.obs_spec == jax.ShapeDtypeStruct((16, 16, 9), jnp.uint8)
    state = fam.reset(jax.random.key(0))
    assert state.obs.shape == (8, 16, 16, 9) and state.obs.dtype == jnp.uint8
    assert np.array_equal(state.obs[..., :3], state.obs[..., 6:])
    action = jnp.full((8, fam.action_size), 0.7)
    jaxpr = str(jax.make_jaxpr(fam.step)(state, action))
    assert "callback" not in jaxpr and "pure_callback" not in jaxpr
    stepped = fam.step(state, action)
    assert np.array_equal(stepped.obs[..., :6], state.obs[..., 3:])
    # Member 3's frame drawn alone, outside the step (jitted: eagerly it is ~500 op compiles).
    newest = jax.jit(lambda env: fam.frame(fam.member_model(3), jax.tree.map(lambda x: x[3], env)))(stepped.env)
    assert np.array_equal(stepped.obs[3, ..., 6:], newest)
    for _ in range(10):
        stepped = fam.step(stepped, action)
    assert not np.array_equal(stepped.obs[..., 6:], state.obs[..., 6:])  # the cart moved into view


def test_sticky_pixels_repeat_the_last_frame_and_pixels_plus_state_carries_both(family):
    fam = family("cartpole_swingup_v0", obs="pixels+state", image_size=16, sticky_p=1.0)
    assert set(fam.obs_spec) == {"pixels", "state"} and fam.obs_size is None
    state = fam.reset(jax.random.key(1))
    stepped = fam.step(state, jnp.ones((8, fam.action_size)))
    # With p = 1 every new observation is dropped: the stack shifts in a copy of its last frame.
    assert np.array_equal(stepped.obs["pixels"][..., 6:], state.obs["pixels"][..., 6:])
    assert np.array_equal(stepped.obs["state"], state.obs["state"])
    assert not np.array_equal(stepped.env.obs, state.env.obs)


def test_bad_render_options_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown obs 'rgb'"):
        envs.make("cartpole_swingup_v0", obs="rgb")
    with pytest.raises(ValueError, match="image_size"):
        envs.make("cartpole_swingup_v0", obs="pixels", image_size=4)
    with pytest.raises(ValueError, match="frame_stack"):
        envs.make("cartpole_swingup_v0", obs="pixels", frame_stack=0)


def test_camera_out_of_range_is_refused(family):
    model = family("cartpole_swingup_v0").mj_models[0]
    with pytest.raises(ValueError, match="camera 5 does not exist"):
        render.RenderSpec.of(model, height=8, width=8, camera=5)
