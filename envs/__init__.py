"""HiP-BMDP families of DeepMind Control tasks on MJX.

    fam = envs.make("walker_run_v1")   # eight members A..H stepped as one batched model
    state = fam.reset(key); state = fam.step(state, action)   # action [8, A]
"""

from envs.families import MEMBERS, PAPER_SPLIT, FamilySpec, names, register
from envs.family import OBSERVATIONS, Family, FamilyState
from envs.fidelity import FIDELITIES


def make(name: str, **options) -> Family:
    """Builds a registered family. Options: fidelity ("fast" | "dmc"), action_repeat,
    episode_length (agent steps), sticky_p, envs_per_member, auto_reset; obs ("state" |
    "pixels" | "pixels+state") with image_size (64; the paper's 84), camera (0, as the
    original) and frame_stack (3)."""
    from envs import families

    return Family(families.get(name), **options)


__all__ = ["FIDELITIES", "MEMBERS", "OBSERVATIONS", "PAPER_SPLIT", "Family", "FamilySpec", "FamilyState", "make",
           "names", "register"]
