"""The config sections only some algorithms read: `hipbmdp` (HiP-BMDP, nobisim, DeepMDP),
`baselines` (PCGrad, GradNorm, Distral) and `pearl` (PEARL, PEARL + HiP-BMDP). `hipjax.config`
assembles them into the run's `Config`."""

from __future__ import annotations

import dataclasses

from hipjax.knobs import _in_range, _is_int, _positive, _positive_ints, _validate, _widths, knob


@dataclasses.dataclass(frozen=True)
class HiPBMDPConfig:
    """Task encoder ψ, Gaussian dynamics T(z, a, θ), reward model, and the task-bisimulation
    loss (used by hipbmdp, hipbmdp_nobisim and, without ψ, deepmdp). The encoder φ is `sac`'s.

    Loss scales (per sample, then averaged over the batch):
      model_loss "mse"       L_T = mean over the latent dims of (T(z, a, θ) − φ(o'))²: eq. 3's MSE
                 "half_mse"  0.5 × that: the original code's `0.5 * mean(diff²)` (exactly ½ "mse")
                 "nll"       mean over the latent dims of the Gaussian NLL (σ learned)
      bisim_loss "per_sample"       mean over pairs of (‖θ_i − θ_j‖ − W2_ij)²: eq. 3's MSE
                 "batch_frobenius"  (‖Θ − Θ'‖_F − ‖W‖₂)², the original code's one norm over the
                                    whole batch of N pairs: at most N × "per_sample" (equal when the
                                    θ distances are proportional to the W2 distances)
    """

    theta_dim: int = knob(50, "size of θ = ψ(id); ψ is an embedding -> ReLU -> psi_hidden -> ReLU -> theta_dim")
    psi_hidden: int = knob(100, "hidden width of the task encoder ψ")
    model_hidden: int = knob(200, "hidden width of the dynamics T and the reward model")
    alpha_psi: float | None = knob(None, "weight α_ψ of the task-bisimulation loss; none: the family's value "
                                            "(the paper's table, else 0.01)")
    model_loss: str = knob("mse", "L_T's form: per-dim MSE (eq. 3), half of it (the original code), or Gaussian "
                                  "NLL", choices=("mse", "half_mse", "nll"))
    bisim_loss: str = knob("per_sample", "mean over pairs (eq. 3) or the original's one norm over the batch",
                           choices=("per_sample", "batch_frobenius"))
    pairing: str = knob("same_latent", "W2 between two tasks' predictions from the same latents (eq. 2, the "
                                       "original) or from each task's own states (eq. 3; needs update=joint)",
                        choices=("same_latent", "own_states"))
    w2_action: str = knob("buffer", "action at which W2 is taken: the buffer's (the original) or π(s) (eq. 3)",
                          choices=("buffer", "policy"))
    freeze_psi: bool = knob(False, "ψ never steps (the original's nobisim, whose ψ optimiser never steps)")
    task_encoder: bool = knob(True, "learn ψ and condition on θ (false: DeepMDP, --algo deepmdp)")
    model_lr: float = knob(1e-3, "Adam learning rate of φ, ψ, T and the reward model on the model losses")
    model_weight: float = knob(1.0, "weight of the dynamics loss L_T")
    reward_weight: float = knob(1.0, "weight of the reward loss")
    decoder_weight: float = knob(1.0, "weight of the next-frame reconstruction loss on pixels (the original's: the "
                                      "stack decoded from T's predicted latent, MSE to its 5-bit dequantised target)")
    fewshot_transitions: int = knob(100, "transitions collected per held-out member to fit θ few-shot")
    fewshot_steps: int = knob(100, "gradient steps of the few-shot θ fit")
    fewshot_lr: float = knob(1e-2, "Adam learning rate of the few-shot θ fit")

    def __post_init__(self):
        _validate(self, "hipbmdp.", [
            *_positive_ints(self, "theta_dim", "psi_hidden", "model_hidden", "fewshot_transitions", "fewshot_steps"),
            *([] if self.alpha_psi is None else [_in_range(self, "alpha_psi", 0.0, float("inf"), hi_open=True)]),
            *_positive(self, "model_lr", "fewshot_lr"),
            _in_range(self, "model_weight", 0.0, float("inf"), hi_open=True),
            _in_range(self, "reward_weight", 0.0, float("inf"), hi_open=True),
            _in_range(self, "decoder_weight", 0.0, float("inf"), hi_open=True),
        ])


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The multi-task baselines' knobs (pcgrad, gradnorm, distral); their SAC is `sac`'s."""

    pcgrad_mode: str = knob("one", "PCGrad projects against one random other task per update (the paper) or "
                                   "against all (PCGrad's paper)", choices=("one", "all"))
    gradnorm_alpha: float = knob(1.0, "GradNorm's asymmetry α")
    gradnorm_lr: float = knob(1e-6, "Adam learning rate of GradNorm's task weights")
    gradnorm_min_weight: float = knob(1e-3, "GradNorm's weights are clamped below this, then renormalised to sum "
                                            "to the number of tasks")
    gradnorm_reference: str = knob("initial", "GradNorm's loss ratio against L_i(0) or against the last update's "
                                              "(mtrl's code)", choices=("initial", "previous"))
    distral_alpha: float | None = knob(None, "Distral's α; none: the family's value (the paper's table)")
    distral_kl: str = knob("central_to_task", "π0's loss: KL(π0‖π_i) (mtrl's code) or KL(π_i‖π0) (Distral's "
                                              "paper)", choices=("central_to_task", "task_to_central"))
    distral_regularise_actor: bool = knob(False, "the task actors also minimise -α log π0 + α log π_i (mtrl: the "
                                                 "plain SAC actor loss)")
    distral_eval_policy: str = knob("task", "Distral's deterministic policy on training members: π_i or π0 "
                                            "(mtrl's)", choices=("task", "central"))
    distral_data: str = knob("own", "each task learner's batch: its own member's rows, or rows of all members "
                                    "(mtrl's shared buffer; needs update=joint)", choices=("own", "shared"))

    def __post_init__(self):
        _validate(self, "baselines.", [
            _in_range(self, "gradnorm_alpha", 0.0, float("inf"), hi_open=True), *_positive(self, "gradnorm_lr"),
            _in_range(self, "gradnorm_min_weight", 0.0, 1.0, lo_open=True),
            *([] if self.distral_alpha is None else
              [_in_range(self, "distral_alpha", 0.0, float("inf"), hi_open=True)]),
        ])


@dataclasses.dataclass(frozen=True)
class PEARLConfig:
    """PEARL (Rakelly et al., 2019) and PEARL + HiP-BMDP (the paper's Algorithm 3): the inference
    network q_φ(z | c), a product of per-transition Gaussians, and the meta-RL evaluation. Values
    are katerakelly/oyster's (configs/default.py, launch_experiment.py) unless said otherwise; its
    SAC values (widths 300x3, learning rates 3e-4, τ 0.005, batch 256) are `sac`'s and come with
    the presets (`Config.preset("cpu", algo="pearl")`, the CLI's default)."""

    latent_size: int = knob(5, "size of z (oyster's latent_size)")
    context_size: int = knob(64, "transitions per context c, drawn from the member's encoder buffer (oyster's "
                                 "embedding_batch_size)")
    context_hidden: tuple[int, ...] = knob((200, 200, 200), "hidden widths of q_φ (oyster's MlpEncoder)")
    context_lr: float = knob(3e-4, "Adam learning rate of q_φ (oyster's context_lr)")
    kl_weight: float = knob(0.1, "weight β of KL(q(z | c) ‖ N(0, I)), summed over members (oyster's kl_lambda)")
    next_obs_in_context: bool = knob(True, "a context transition is (s, a, r, s'), not (s, a, r): the members "
                                           "share their reward function, so only s' tells them apart (oyster's "
                                           "use_next_obs_in_context, whose default is false)")
    prior_episodes: int = knob(1, "per member, episodes acted with z ~ N(0, I); their transitions fill the encoder "
                                  "buffer (oyster: num_steps_prior)")
    posterior_episodes: int = knob(1, "then episodes acted with z ~ q(z | c), c from the encoder buffer; RL data "
                                      "only (oyster: num_extra_rl_steps_posterior, as many steps as the prior's)")
    alpha_phi: float | None = knob(None, "weight α_φ of the HiP-BMDP loss on q_φ (pearl_hipbmdp); none: the "
                                         "paper's 0.01, 0.001 for walker stand")
    model_hidden: int = knob(200, "hidden width of the dynamics T(s, a, z) of the HiP-BMDP loss")
    model_lr: float = knob(3e-4, "Adam learning rate of T")
    model_loss: str = knob("mse", "T's fit: per-dim MSE with σ = 1 (as hipbmdp's default) or Gaussian NLL with "
                                  "σ learned", choices=("mse", "nll"))
    adapt_steps: int = knob(100, "few-shot evaluation: transitions collected online per member, the posterior "
                                 "updated after each (the paper's 100 adaptation steps)")
    adapt_points: int = knob(5, "adaptation steps at which the adapted return is measured, evenly from 0 to "
                                "adapt_steps (the last is the few-shot return)")
    threshold: float | None = knob(None, "a return drawn in the few-shot plots; the summary gives the first "
                                         "evaluation whose held-out few-shot mean passes it")

    def __post_init__(self):
        object.__setattr__(self, "context_hidden", tuple(self.context_hidden))
        _validate(self, "pearl.", [
            _widths(self, "context_hidden"),
            *_positive_ints(self, "latent_size", "context_size", "model_hidden", "adapt_steps", "prior_episodes"),
            ("posterior_episodes", _is_int(self.posterior_episodes, 0),
             f"must be an integer >= 0, got {self.posterior_episodes!r}"),
            ("adapt_points", _is_int(self.adapt_points, 2) and self.adapt_points <= self.adapt_steps + 1,
             f"must be an integer in [2, adapt_steps + 1 = {self.adapt_steps + 1}], got {self.adapt_points!r}"),
            *_positive(self, "context_lr", "model_lr"),
            _in_range(self, "kl_weight", 0.0, float("inf"), hi_open=True),
            *([] if self.alpha_phi is None else [_in_range(self, "alpha_phi", 0.0, float("inf"), hi_open=True)]),
        ])
