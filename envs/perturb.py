"""MjSpec edits that make a family's members: each is `edit(spec, value) -> None`.

Edits act on the spec, never on a compiled model, so that MuJoCo's compiler recomputes what
follows from the change (mass, inertia, bounding volumes, invweights).

"Editing a default class" is done element by element: MjSpec copies class defaults into each
element when the XML is parsed, so changing `spec.find_default(...)` afterwards changes nothing.
An element counts as following its class when its attribute still equals the class default.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

Edit = Callable[[mujoco.MjSpec, float], None]


def _class_name(element) -> str:
    cls = element.classname
    return cls.name if hasattr(cls, "name") else str(cls)


def _elements_following_default(elements, spec, class_name: str, kind: str, attr: str, index):
    """Elements that take `attr` from `class_name`: of that class, or (for the root class "main",
    which every class descends from) of a class that does not override it; and whose value still
    equals the default."""
    sel = slice(None) if index is None else slice(index, index + 1)
    value_of = lambda obj: np.asarray(getattr(obj, attr), dtype=float).reshape(-1)[sel]
    default_value = value_of(getattr(spec.find_default(class_name), kind))
    chosen = []
    for el in elements:
        cls = _class_name(el)
        inherits = cls == class_name or (
            class_name == "main" and np.allclose(value_of(getattr(spec.find_default(cls), kind)), default_value))
        if inherits and np.allclose(value_of(el), default_value):
            chosen.append(el)
    if not chosen:
        raise ValueError(f"no {kind} of class {class_name!r} follows its default {attr}")
    return chosen


def default_geom_friction(class_name: str = "main") -> Edit:
    """Sliding friction of every geom that takes it from `class_name` (floor included)."""

    def edit(spec: mujoco.MjSpec, value: float) -> None:
        for geom in _elements_following_default(spec.geoms, spec, class_name, "geom", "friction", 0):
            geom.friction[0] = value

    return edit


def default_geom_mass(class_name: str) -> Edit:
    """Mass of every geom of `class_name` that keeps the class's mass."""

    def edit(spec: mujoco.MjSpec, value: float) -> None:
        for geom in _elements_following_default(spec.geoms, spec, class_name, "geom", "mass", None):
            geom.mass = value

    return edit


def default_site_size(class_name: str, index: int = 0) -> Edit:
    """`size[index]` of every site of `class_name` that keeps the class's size."""

    def edit(spec: mujoco.MjSpec, value: float) -> None:
        for site in _elements_following_default(spec.sites, spec, class_name, "site", "size", index):
            site.size[index] = value

    return edit


def _geom(spec: mujoco.MjSpec, name: str):
    geom = spec.geom(name)
    if geom is None:
        raise ValueError(f"the model has no geom named {name!r}")
    return geom


def geom_size(name: str, index: int) -> Edit:
    """`size[index]` of the named geom (for a capsule, 0 is the radius and 1 the half-length)."""

    def edit(spec: mujoco.MjSpec, value: float) -> None:
        _geom(spec, name).size[index] = value

    return edit


def capsule_fromto_half_length(name: str) -> Edit:
    """Half-length L of a capsule along x given as `fromto="-L 0 0 L 0 0"`; the radius is kept."""

    def edit(spec: mujoco.MjSpec, value: float) -> None:
        geom = _geom(spec, name)
        start, end = np.asarray(geom.fromto[:3]), np.asarray(geom.fromto[3:])
        centre = (start + end) / 2
        axis = (end - start) / np.linalg.norm(end - start)
        geom.fromto[:3] = centre - value * axis
        geom.fromto[3:] = centre + value * axis

    return edit


def geom_radius_scale(names: tuple[str, ...]) -> Edit:
    """Multiplies the radius (`size[0]`) of each named geom by `value`."""

    def edit(spec: mujoco.MjSpec, value: float) -> None:
        for name in names:
            geom = _geom(spec, name)
            geom.size[0] = geom.size[0] * value

    return edit
