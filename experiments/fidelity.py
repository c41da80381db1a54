"""How far is each physics fidelity ("fast", "dmc") from dm_control, on the same states and actions?

For walker run, cheetah run, cartpole swingup and finger spin, the family member whose parameter
is the DMC default is reset from 16 keys; the same 16 states (qpos, qvel) are loaded into
dm_control (`suite.load(domain, task)`, float64 MuJoCo) and both run the same 100 random actions.
Reported: the error after one control step (observation, reward, physics state) and the
divergence of observations after 10 and 100 control steps, plus the 100-step return. A third row
per task, "dm_control ±1e-6", is dm_control against itself with the initial qvel nudged by 1e-6:
the chaos floor, how much of a long-horizon divergence any tiny difference (float32 included)
would cause.

    PYTHONPATH=. MUJOCO_GL=egl .venv/bin/python experiments/fidelity.py

writes experiments/results/fidelity.md.
"""

from __future__ import annotations

import argparse
import datetime
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import perturb

N_ENVS = 16
N_STEPS = 100
CHAOS_EPS = 1e-6

# task -> (family or FamilySpec, member index with the DMC default, dm_control domain, task)
_CARTPOLE_DMC = envs.FamilySpec(
    name="_fidelity_cartpole", task="CartpoleSwingup", edit=perturb.default_geom_mass("pole"),
    values=(0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45), parameter="pole mass", dmc_default=0.1)
_CHEETAH_DMC = envs.FamilySpec(
    name="_fidelity_cheetah", task="CheetahRun", edit=perturb.capsule_fromto_half_length("torso"),
    values=(0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2), parameter="torso half-length", dmc_default=0.5)
TASKS = {
    "walker run": ("walker_run_v1", 0, "walker", "run"),          # member A: foot .10 = DMC
    "cheetah run": (_CHEETAH_DMC, 0, "cheetah", "run"),            # own spec, member A = DMC .5
    "cartpole swingup": (_CARTPOLE_DMC, 0, "cartpole", "swingup"),  # own spec, member A = DMC .1
    "finger spin": ("finger_spin_v1", 2, "finger", "spin"),        # member C: radius x1.0 = DMC
}


_COUNT = {"body": "nbody", "geom": "ngeom", "joint": "njnt"}


def build(family, fidelity: str) -> envs.Family:
    options = dict(fidelity=fidelity, auto_reset=False, episode_length=10 ** 6)
    if isinstance(family, str):
        return envs.make(family, **options)
    return envs.Family(family, **options)


def member_model(fam: envs.Family, k: int):
    leaves, treedef = jax.tree_util.tree_flatten(fam.model)
    axes = jax.tree_util.tree_leaves(fam.model_axes, is_leaf=lambda x: x is None)
    assert len(axes) == len(leaves)
    return jax.tree_util.tree_unflatten(
        treedef, [leaf if axis is None else leaf[k] for leaf, axis in zip(leaves, axes)])


def mjx_rollout(fam: envs.Family, k: int, keys, qpos, qvel, actions):
    """Resets N envs of member k, loads (qpos, qvel), runs actions [T, N, A]; returns numpy
    obs [T, N, O], reward [T, N], qpos [T, N, nq], qvel [T, N, nv]."""
    model = member_model(fam, k)

    @jax.jit
    def run(keys, qpos, qvel, actions):
        state = jax.vmap(lambda key: fam._reset_one(model, key, jnp.int32(k)))(keys)
        data = state.env.data.replace(qpos=qpos, qvel=qvel,
                                      qacc_warmstart=jnp.zeros_like(state.env.data.qacc_warmstart))
        state = state.replace(env=state.env.replace(data=data))

        def body(state, action):
            state = jax.vmap(lambda s, a: fam._step_one(model, s, a))(state, action)
            d = state.env.data
            return state, (state.next_obs, state.reward, d.qpos, d.qvel)

        return jax.lax.scan(body, state, actions)[1]

    return [np.asarray(x, np.float64) for x in run(keys, qpos, qvel, actions)]


def dmc_rollout(domain: str, task: str, qpos, qvel, actions, round_to_float32: bool = False):
    """dm_control from each (qpos, qvel) under the actions. round_to_float32: after every control
    step, store qpos and qvel as float32 values (then `forward`), a float64 simulation that loses
    float32's precision once per step."""
    from dm_control import suite

    env = suite.load(domain, task)
    obs, rew, qp, qv = [], [], [], []
    for i in range(qpos.shape[0]):
        env.reset()
        physics = env.physics
        with physics.reset_context():
            physics.data.qpos[:] = qpos[i]
            physics.data.qvel[:] = qvel[i]
        o_i, r_i, p_i, v_i = [], [], [], []
        for t in range(actions.shape[0]):
            ts = env.step(actions[t, i])
            o_i.append(np.concatenate([np.ravel(v) for v in ts.observation.values()]))
            r_i.append(ts.reward)
            p_i.append(physics.data.qpos.copy())
            v_i.append(physics.data.qvel.copy())
            if round_to_float32:
                physics.data.qpos[:] = physics.data.qpos.astype(np.float32)
                physics.data.qvel[:] = physics.data.qvel.astype(np.float32)
                physics.forward()
        obs.append(o_i), rew.append(r_i), qp.append(p_i), qv.append(v_i)
    tr = lambda x: np.swapaxes(np.asarray(x, np.float64), 0, 1)  # [N, T, ...] -> [T, N, ...]
    return tr(obs), tr(rew), tr(qp), tr(qv), env


def compare(ref, other) -> dict:
    r_obs, r_rew, r_qp, r_qv = ref
    o_obs, o_rew, o_qp, o_qv = other
    e_obs = np.abs(o_obs - r_obs)
    e_rew = np.abs(o_rew - r_rew)
    e_state = np.maximum(np.abs(o_qp - r_qp).max(-1), np.abs(o_qv - r_qv).max(-1))
    ret = np.abs(o_rew.sum(0) - r_rew.sum(0))
    return {
        "obs1_max": e_obs[0].max(), "obs1_mean": e_obs[0].mean(),
        "rew1_max": e_rew[0].max(), "rew1_mean": e_rew[0].mean(),
        "state1_max": e_state[0].max(),
        "obs10_max": e_obs[9].max(), "obs10_mean": e_obs[9].mean(),
        "obs100_max": e_obs[-1].max(), "obs100_mean": e_obs[-1].mean(),
        "ret100_mean": ret.mean(), "ret100_ref": np.abs(r_rew.sum(0)).mean(),
        "nonfinite": int((~np.isfinite(o_obs)).any(axis=(0, 2)).sum()),
    }


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="experiments/results/fidelity.md")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="*", default=None, help="a subset of the task labels")
    args = parser.parse_args(argv)
    tasks = {k: v for k, v in TASKS.items() if args.only is None or k in args.only}

    rows, notes = [], []
    started = time.time()
    for label, (family, k, domain, task) in tasks.items():
        t_index = list(TASKS).index(label)  # the same seeds with or without --only
        rng = np.random.default_rng(args.seed + t_index)
        keys = jax.random.split(jax.random.key(args.seed + t_index), N_ENVS)
        fams = {f: build(family, f) for f in envs.FIDELITIES}
        # The common initial states: the dmc family's reset states of the DMC member.
        state = jax.vmap(lambda key: fams["dmc"]._reset_one(member_model(fams["dmc"], k), key,
                                                            jnp.int32(k)))(keys)
        qpos = np.asarray(state.env.data.qpos, np.float64)
        qvel = np.asarray(state.env.data.qvel, np.float64)
        actions = rng.uniform(-1, 1, (N_STEPS, N_ENVS, fams["dmc"].action_size))

        t0 = time.time()
        ref = dmc_rollout(domain, task, qpos, qvel, actions)
        dmc_env = ref[-1]
        ref = ref[:4]
        mj_ref = dmc_env.physics.model._model  # the mujoco.MjModel
        mj_ours = fams["dmc"].mj_models[k]
        # Compare by name: Playground's finger has an extra (massless, mocap) target body.
        for field, kind in (("body_mass", "body"), ("body_inertia", "body"), ("geom_size", "geom"),
                            ("geom_friction", "geom"), ("dof_damping", "joint")):  # 1 dof per joint here
            ids = [getattr(mj_ours, kind)(getattr(mj_ref, kind)(i).name).id
                   for i in range(getattr(mj_ref, _COUNT[kind]))]
            if not np.allclose(getattr(mj_ref, field), getattr(mj_ours, field)[ids], atol=1e-9):
                notes.append(f"{label}: compiled `{field}` differs from dm_control's")
        for option in ("timestep", "integrator", "cone", "solver", "iterations", "ls_iterations",
                       "tolerance", "disableflags", "enableflags"):
            theirs, ours = getattr(mj_ref.opt, option), getattr(mj_ours.opt, option)
            if theirs != ours:
                notes.append(f"{label}: dmc `opt.{option}` is {ours}, dm_control's {theirs}")
        perturbed = qvel + CHAOS_EPS * np.random.default_rng(99).choice([-1.0, 1.0], qvel.shape)
        floor = dmc_rollout(domain, task, qpos, perturbed, actions)[:4]
        rounded = dmc_rollout(domain, task, qpos, qvel, actions, round_to_float32=True)[:4]
        dmc_s = time.time() - t0
        rows.append((label, "dm_control ±1e-6", compare(ref, floor), dmc_s))
        rows.append((label, "dm_control f32 state", compare(ref, rounded), dmc_s))
        for fidelity, fam in fams.items():
            t0 = time.time()
            out = mjx_rollout(fam, k, keys, jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32),
                              jnp.asarray(actions, jnp.float32))
            rows.append((label, fidelity, compare(ref, out), time.time() - t0))
            print(label, fidelity, f"{rows[-1][2]['obs1_max']:.2e}", f"{time.time() - t0:.1f}s",
                  file=sys.stderr, flush=True)
        fam_opts = fams["dmc"].mj_models[k].opt
        notes.append(f"{label}: member {envs.MEMBERS[k]} of `{fams['dmc'].name}` "
                     f"(value {fams['dmc'].values[k]}); dmc timestep {fam_opts.timestep}, "
                     f"substeps/control step: fast {fams['fast'].n_substeps}, dmc {fams['dmc'].n_substeps}")

    total = time.time() - started
    lines = [
        "# Fidelity: MJX families vs dm_control",
        "",
        f"Command: `PYTHONPATH=. MUJOCO_GL=egl .venv/bin/python experiments/fidelity.py` "
        f"(seed {args.seed}), run {datetime.date.today().isoformat()}, {total:.0f} s on the 2-core CPU "
        f"machine; jax {jax.__version__}, float32 MJX (`impl=\"jax\"`) vs float64 MuJoCo in dm_control.",
        "",
        f"{N_ENVS} reset states of the DMC-default member per task, loaded into dm_control "
        f"(`suite.load`), the same uniform random actions for {N_STEPS} control steps. Errors are "
        "absolute, over all envs and observation entries. `state` is max |Δqpos|, |Δqvel| after one "
        "step. `return` is the mean |Δ(sum of 100 rewards)| next to the mean dm_control return. "
        f"Two reference rows show how far any tiny difference grows (the chaos floor of the 10/100-step "
        f"columns): `dm_control ±1e-6` is dm_control against itself with the initial qvel nudged by "
        f"{CHAOS_EPS:g}; `dm_control f32 state` stores qpos and qvel as float32 after every control "
        "step (float32 round-off injected once per step, as MJX suffers it on every operation).",
        "",
        "| task | vs dm_control | obs 1 step max | obs 1 step mean | reward 1 step max | reward 1 step mean "
        "| state 1 step max | obs 10 max | obs 10 mean | obs 100 max | obs 100 mean | return Δ (ref) | s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, kind, r, secs in rows:
        lines.append(
            f"| {label} | {kind} | {r['obs1_max']:.2e} | {r['obs1_mean']:.2e} | {r['rew1_max']:.2e} | "
            f"{r['rew1_mean']:.2e} | {r['state1_max']:.2e} | {r['obs10_max']:.2e} | {r['obs10_mean']:.2e} | "
            f"{r['obs100_max']:.2e} | {r['obs100_mean']:.2e} | {r['ret100_mean']:.3f} ({r['ret100_ref']:.2f}) "
            f"| {secs:.0f} |" + (f" {r['nonfinite']} envs non-finite" if r["nonfinite"] else ""))
    lines += ["", "Notes:", ""] + [f"- {n}" for n in notes] + [
        "- `s`: wall seconds for that row's rollouts (MJX rows include compiling).",
        "- walker `fast` observations carry Playground's torso zz orientation in the height slot "
        "(index 14); `dmc` restores dm_control's torso height. `fast` also reads positions one "
        "substep stale (MJX step is forward-then-integrate), `dmc` re-syncs them (see "
        "envs/fidelity.py).",
        "",
    ]
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
