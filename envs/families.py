"""The registry of HiP-BMDP families: name -> FamilySpec.

Values are those of the original environments (facebookresearch/mtenv), see
`shared/REFERENCE.md`; members are ordered by the parameter, A..H.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import mujoco

from envs import perturb

MEMBERS = ("A", "B", "C", "D", "E", "F", "G", "H")
# Train on B, C, F, G; interpolate to D, E; extrapolate to A, H (the paper's protocol).
PAPER_SPLIT: Mapping[str, tuple[int, ...]] = {
    "train": (1, 2, 5, 6),
    "interpolation": (3, 4),
    "extrapolation": (0, 7),
}


@dataclasses.dataclass(frozen=True)
class FamilySpec:
    """What makes a family: a Playground DMC task, one MjSpec edit, eight values, a split.

    task: a MuJoCo Playground `dm_control_suite` environment name, e.g. "WalkerRun".
    edit: `edit(spec, value)` applied to the task's MjSpec before compiling each member.
    values: the eight parameter values, ordered; member i gets values[i].
    split: member indices per split; every member in exactly one split, `train` not empty.
    parameter: what the values mean, for docs and plots.
    dmc_default: the parameter's value in the DMC original (None where it has no single value).
    """

    name: str
    task: str
    edit: Callable[[mujoco.MjSpec, float], None]
    values: tuple[float, ...]
    parameter: str
    dmc_default: float | None = None
    split: Mapping[str, tuple[int, ...]] = dataclasses.field(default_factory=lambda: dict(PAPER_SPLIT))
    notes: str = ""

    def __post_init__(self):
        if len(self.values) != len(MEMBERS):
            raise ValueError(
                f"family {self.name!r}: needs exactly {len(MEMBERS)} values (members A..H), "
                f"got {len(self.values)}"
            )
        if list(self.values) != sorted(self.values) or len(set(self.values)) != len(self.values):
            raise ValueError(f"family {self.name!r}: values must be strictly increasing, got {self.values}")
        if "train" not in self.split or not self.split["train"]:
            raise ValueError(f"family {self.name!r}: the split needs a non-empty 'train' entry")
        seen = sorted(i for ids in self.split.values() for i in ids)
        if seen != list(range(len(MEMBERS))):
            raise ValueError(
                f"family {self.name!r}: the split must place each member index 0..7 exactly once, "
                f"got {dict(self.split)}"
            )


_REGISTRY: dict[str, FamilySpec] = {}


def register(spec: FamilySpec, *, overwrite: bool = False) -> FamilySpec:
    """Adds a family to the registry, so `envs.make(spec.name)` builds it."""
    if spec.name in _REGISTRY and not overwrite:
        raise ValueError(f"a family named {spec.name!r} is already registered (pass overwrite=True)")
    _REGISTRY[spec.name] = spec
    return spec


def get(name: str) -> FamilySpec:
    if name not in _REGISTRY:
        raise ValueError(f"unknown family {name!r}; known families: {', '.join(names())}")
    return _REGISTRY[name]


def names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


_WALKER_FRICTION = (0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6)
_WALKER_FOOT = (0.10, 0.11, 0.12, 0.13, 0.14, 0.15, 0.16, 0.17)

for _task, _suffix in (("WalkerRun", "run"), ("WalkerWalk", "walk"), ("WalkerStand", "stand")):
    register(FamilySpec(
        name=f"walker_{_suffix}_v0", task=_task,
        edit=perturb.default_geom_friction("main"), values=_WALKER_FRICTION,
        parameter="sliding friction of every geom (floor included)", dmc_default=0.7,
        notes="MuJoCo takes the larger friction of two touching geoms, so the walker's and the "
              "floor's change together, as in the original's default-class edit.",
    ))
    register(FamilySpec(
        name=f"walker_{_suffix}_v1", task=_task,
        edit=perturb.geom_size("left_foot", 1), values=_WALKER_FOOT,
        parameter="half-length of the left foot capsule", dmc_default=0.10,
        notes="Member A is the DMC walker.",
    ))

register(FamilySpec(
    name="cartpole_swingup_v0", task="CartpoleSwingup",
    edit=perturb.default_geom_mass("pole"), values=(0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.55),
    parameter="mass of the pole geom", dmc_default=0.1,
))
register(FamilySpec(
    name="cheetah_run_v0", task="CheetahRun",
    edit=perturb.capsule_fromto_half_length("torso"), values=(0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4),
    parameter="half-length of the torso capsule (radius kept)",
    dmc_default=0.5,
    notes="The thighs stay attached at +-0.5 along the torso, as in the original. The cheetah XML's "
          "`settotalmass=\"14\"` rescales every body so the total stays 14: a longer torso takes a "
          "larger share and the other links get lighter (torso 7.11 of 14 at A = .7, 9.05 at H = 1.4; "
          "the thighs, shins and feet lose as much).",
))
register(FamilySpec(
    name="finger_spin_v0", task="FingerSpin",
    edit=perturb.default_site_size("finger", 0), values=(0.075, 0.10, 0.125, 0.15, 0.175, 0.20, 0.225, 0.25),
    parameter="first size of the finger's touch-sensor sites", dmc_default=0.025,
    notes="Faithful to the original, which changes only the touch-sensor sites: no mass, no "
          "collision, nothing visible. Members differ only in the two `touch` entries of the "
          "observation (how large a volume counts as touching). MJX keeps `site_size` static, "
          "so in the batched MJX step all eight members use member A's sites (a warning says "
          "so at build); even in MuJoCo C the touch readings of sites .075 and .25 differed in 3 "
          "of 9000 random-action steps. The family is kept for faithfulness; for a real "
          "difference between members use finger_spin_v1.",
))
register(FamilySpec(
    name="finger_spin_v1", task="FingerSpin",
    edit=perturb.geom_radius_scale(("proximal", "distal", "fingertip")),
    values=(0.6, 0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0),
    parameter="radius multiplier of the finger's three capsule geoms", dmc_default=1.0,
    notes="A physical finger family (not in the paper): thicker capsules are heavier (inertia "
          "and mass follow the radius) and the fingertip, the only colliding finger geom besides "
          "the proximal link, meets the spinner earlier. Member C is the DMC finger.",
))
