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


@pytest.mark.slow
def test_pixel_observations_are_rendered_inside_the_jitted_step_and_stick_with_the_state(family):
    """uint8 [members, H, W, 3 * stack] beside the state; a reset stacks its first frame; a step
    pushes one new frame, drawn from the physics after the whole action repeat, or, where the
    observation sticks, the last frame and the last state seen, both; no host callback in the step.
    One family (pixels+state, sticky, action repeat) for all of it: its step is one compile."""
    fam = family("cartpole_swingup_v0", obs="pixels+state", image_size=16, action_repeat=2, sticky_p=0.5)
    assert set(fam.obs_spec) == {"pixels", "state"} and fam.obs_size is None
    assert fam.obs_spec["pixels"] == jax.ShapeDtypeStruct((16, 16, 9), jnp.uint8)
    state = fam.reset(jax.random.key(0))
    pixels = state.obs["pixels"]
    assert pixels.shape == (8, 16, 16, 9) and pixels.dtype == jnp.uint8
    assert np.array_equal(pixels[..., :3], pixels[..., 6:])
    action = jnp.full((8, fam.action_size), 0.7)
    jaxpr = str(jax.make_jaxpr(fam.step)(state, action))
    assert "callback" not in jaxpr and "pure_callback" not in jaxpr
    for _ in range(10):       # until the cart is in view and moves by pixels
        before, state = state, fam.step(state, action)
    assert not np.array_equal(state.obs["pixels"][..., 6:], pixels[..., 6:])
    assert np.array_equal(state.obs["pixels"][..., :6], before.obs["pixels"][..., 3:])   # pushed once
    # Each member's frame drawn alone, on its own unbatched model, outside the step (jitted:
    # eagerly it is ~500 op compiles).
    draw = jax.jit(fam.frame)
    stuck = []
    for m in range(8):
        drawn = draw(fam.member_model(m), jax.tree.map(lambda x: x[m], state.env))
        newest, seen = state.obs["pixels"][m, ..., 6:], state.obs["state"][m]
        # The physics moved every member (its state changed), whether or not the agent sees it.
        assert not np.array_equal(state.env.obs[m], before.env.obs[m]), m
        if np.array_equal(seen, before.obs["state"][m]):                 # stuck: nothing new seen
            stuck.append(m)
            assert np.array_equal(newest, before.obs["pixels"][m, ..., 6:]), m
            assert not np.array_equal(newest, drawn), m                   # so the check can fail
        else:
            assert np.array_equal(seen, state.env.obs[m]) and np.array_equal(newest, drawn), m
    assert 0 < len(stuck) < 8, stuck        # both cases occur at this key (p = 0.5)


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
