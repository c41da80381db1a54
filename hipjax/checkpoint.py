"""Orbax checkpoints of the whole train state (agent, replay, simulators, RNG, step) with the
config beside it. Orbax writes each step to a temporary folder and renames it when complete,
so a crash mid-save leaves the previous checkpoint intact."""

from __future__ import annotations

import os

import jax
import orbax.checkpoint as ocp

from hipjax import distributed
from hipjax.config import RESUMABLE_FIELDS, Config, ConfigError, differences


class CheckpointMismatch(ConfigError):
    pass


def manager(run_dir: str) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=2, enable_async_checkpointing=False,
                                           cleanup_tmp_directories=True)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(run_dir, "checkpoints")), options=options)


def _payload(state) -> dict:
    # Leaves by position; Orbax refuses zero-size arrays (e.g. mjx.Data.act of a model without
    # activations), and those carry nothing to restore.
    return {str(i): leaf for i, leaf in enumerate(jax.tree.leaves(state)) if leaf.size}


def _layout(state) -> list:
    """Shape and dtype of every leaf: a checkpoint restores by leaf position, so a state of
    another layout (another hipjax version's agent, say) must be refused, not misread."""
    return [[list(leaf.shape), str(leaf.dtype)] for leaf in jax.tree.leaves(state)]


def save(mgr: ocp.CheckpointManager, state, config: Config) -> None:
    step = distributed.scalar(state.step)
    if step in mgr.all_steps():
        return
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_payload(state)),
                                           config=ocp.args.JsonSave(config.to_dict()),
                                           layout=ocp.args.JsonSave(_layout(state))))
    mgr.wait_until_finished()


def check_compatible(saved: Config, config: Config) -> None:
    diffs = {k: v for k, v in differences(saved, config).items() if k not in RESUMABLE_FIELDS}
    if diffs:
        raise CheckpointMismatch(
            "the checkpoint was written by a different config; these fields differ (saved != requested):\n  "
            + "\n  ".join(f"{k}: {a!r} != {b!r}" for k, (a, b) in diffs.items())
            + "\nResume with the saved config (`--resume --out DIR` alone uses it; only "
            + ", ".join(RESUMABLE_FIELDS) + " may change) or start a new run with another --out.")


def saved_config(mgr: ocp.CheckpointManager) -> Config | None:
    step = mgr.latest_step()
    if step is None:
        return None
    return Config.from_dict(mgr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"])


def _restore_target(leaf) -> jax.ShapeDtypeStruct:
    """A leaf's shape, dtype and placement. An abstract state's leaves (the video's) have no
    placement: Orbax would restore them onto the devices that saved them and refuse where those
    are not all here (a two-device run on a one-device machine), so they go to the default device."""
    target = ocp.utils.to_shape_dtype_struct(leaf)
    if target.sharding is None:
        target = jax.ShapeDtypeStruct(target.shape, target.dtype,
                                      sharding=jax.sharding.SingleDeviceSharding(jax.devices()[0]))
    return target


def restore(mgr: ocp.CheckpointManager, abstract_state, config: Config):
    """The latest checkpoint, after checking it was written by a compatible config."""
    saved = saved_config(mgr)
    if saved is None:
        return None
    check_compatible(saved, config)
    step = mgr.latest_step()
    try:
        layout = mgr.restore(step, args=ocp.args.Composite(layout=ocp.args.JsonRestore()))["layout"]
    except Exception:
        layout = None
    expected = _layout(abstract_state)
    if layout != expected:
        first = next((i for i, (a, b) in enumerate(zip(layout or [], expected)) if a != b), None)
        raise CheckpointMismatch(
            f"the checkpoint at step {step} holds a train state of another layout ("
            + ("no layout saved: written by an older hipjax" if layout is None else
               f"{len(layout)} leaves saved, {len(expected)} expected"
               + (f"; leaf {first} is {layout[first]} there, {expected[first]} here" if first is not None else ""))
            + "), although its config matches. It was kept as it is; resume it with the hipjax "
              "version that wrote it, or start a new run with another --out.")
    target = jax.tree.map(_restore_target, _payload(abstract_state))
    restored = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))["state"]
    leaves, treedef = jax.tree.flatten(abstract_state)
    leaves = [restored.get(str(i), leaf) for i, leaf in enumerate(leaves)]
    return jax.tree.unflatten(treedef, leaves)
