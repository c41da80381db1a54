"""Config.preset("paper") against the paper and the original code (shared/REFERENCE.md, whose
values are restated here so the test needs nothing outside the repository)."""

import pytest

import hipjax
from hipjax.agents import distral, hipbmdp
from hipjax.config import ALGOS, ConfigError

# shared/REFERENCE.md, "Training setup of the original (multi-task RL)" and the α tables.
REFERENCE = {
    "steps": 1_000_000, "seeds": 10, "warmup_steps": 1_500, "eval_every": 10_000, "eval_episodes": 10,
    "sac.hidden": (1024, 1024), "sac.actor_lr": 1e-3, "sac.critic_lr": 1e-3, "sac.alpha_lr": 1e-4,
    "sac.alpha_beta1": 0.5, "sac.init_temperature": 0.1, "sac.discount": 0.99, "sac.critic_tau": 0.01,
    "sac.encoder_tau": 0.05, "sac.actor_update_period": 2, "sac.target_update_period": 2,
    "sac.log_std_min": -10.0, "sac.log_std_max": 2.0, "sac.latent_dim": 50, "hipbmdp.model_lr": 1e-3,
    "hipbmdp.theta_dim": 50, "env.fidelity": "dmc", "env.action_repeat": 2,
}
ALPHA_PSI = {"finger_spin_v0": 0.1, "cheetah_run_v0": 0.1, "walker_run_v0": 1.0, "walker_run_v1": 0.01}
# katerakelly/oyster configs/default.py and launch_experiment.py: PEARL's SAC and its replay.
PEARL_REFERENCE = {"sac.hidden": (300, 300, 300), "sac.actor_lr": 3e-4, "sac.critic_lr": 3e-4,
                   "sac.critic_tau": 0.005, "sac.init_temperature": 0.2, "sac.actor_update_period": 1,
                   "sac.target_update_period": 1, "batch_size": 256,
                   "updates_per_step": 1, "update": "joint", "replay_capacity": 1_000_000,
                   "pearl.latent_size": 5, "pearl.context_size": 64, "pearl.kl_weight": 0.1,
                   "pearl.context_lr": 3e-4, "pearl.context_hidden": (200, 200, 200)}
DISTRAL_ALPHA = {"finger_spin_v0": 0.05, "cheetah_run_v0": 0.01, "walker_run_v0": 0.05, "walker_run_v1": 0.01}


def _get(config, dotted):
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


@pytest.mark.parametrize("algo", ALGOS)
def test_paper_preset_is_what_the_paper_ran_for_every_algorithm(algo):
    config = hipjax.Config.preset("paper", algo=algo, **{"env.name": "cheetah_run_v0"})
    pearl = algo.startswith("pearl")
    reference = {**REFERENCE, **PEARL_REFERENCE} if pearl else REFERENCE
    for field, value in reference.items():
        assert _get(config, field) == value, field
    assert config.env.name == "cheetah_run_v0" and config.algo == algo
    if pearl:
        return
    assert config.replay_capacity == 1_000_000 // 4          # one shared buffer of 1e6, four members
    if algo in ("pcgrad", "gradnorm"):
        # One stratified batch; as many gradient steps per loop step as the per-member methods, on
        # as many samples each (4 × 32 = 128).
        assert (config.update, config.updates_per_step, config.batch_size) == ("joint", 4, 32)
    else:
        assert (config.update, config.updates_per_step, config.batch_size) == ("per_task", 1, 128)


def test_paper_preset_replay_follows_the_training_members_and_keeps_overrides():
    config = hipjax.Config.preset("paper", **{"env.name": "walker_run_v1", "env.train_members": (1, 2, 5)})
    assert config.replay_capacity == 1_000_000 // 3 and config.env.train_members == (1, 2, 5)
    assert config.env.fidelity == "dmc"
    assert hipjax.Config.preset("paper", steps=5_000, **{"env.fidelity": "fast"}).env.fidelity == "fast"
    assert hipjax.Config.preset("paper", steps=5_000).steps == 5_000


def test_per_family_constants_of_the_paper_preset():
    for name, value in ALPHA_PSI.items():
        assert hipbmdp.alpha_psi(hipjax.Config.preset("paper", algo="hipbmdp", **{"env.name": name})) == value
    for name, value in DISTRAL_ALPHA.items():
        assert distral.distral_alpha(hipjax.Config.preset("paper", algo="distral", **{"env.name": name})) == value


def test_unknown_preset_and_option_values_are_refused():
    with pytest.raises(ValueError, match="unknown preset"):
        hipjax.Config.preset("laptop")
    for field, value in (("hipbmdp.model_loss", "l1"), ("hipbmdp.bisim_loss", "cosine"),
                         ("hipbmdp.w2_action", "random"), ("sac.encoder", "conv")):
        with pytest.raises(ValueError, match=f"config field '{field}'"):
            hipjax.replace(hipjax.Config(), **{field: value})
    with pytest.raises(ValueError, match="needs update='joint'"):
        hipjax.replace(hipjax.Config(), algo="distral", update="per_task", **{"baselines.distral_data": "shared"})
    with pytest.raises(ValueError, match="latent model needs an encoder"):
        hipjax.replace(hipjax.Config(), algo="deepmdp", **{"sac.encoder": "none"})


def test_pixel_options_are_checked():
    assert hipjax.Config.preset("paper", env="cheetah_run_v0").env.image_size == 84   # the paper's frames
    assert hipjax.Config().env.image_size == 64 and hipjax.Config().env.frame_stack == 3
    assert hipjax.EnvConfig(obs="pixels").obs == "pixels"
    with pytest.raises(ConfigError, match="agents read one observation"):
        hipjax.EnvConfig(obs="pixels+state")
    with pytest.raises(ConfigError, match="image_size"):
        hipjax.EnvConfig(image_size=4)
    with pytest.raises(ConfigError, match="frame_stack"):
        hipjax.EnvConfig(frame_stack=0)
