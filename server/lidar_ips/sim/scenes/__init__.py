"""Built-in scenes, by name: ``build_scene("paper-room", seed, variant)``.

A name may carry its variant after a colon (``paper-room:flush+e-left``); an explicit
``variant`` argument wins over the name's.
"""

from __future__ import annotations

from collections.abc import Callable

from lidar_ips.errors import SceneError
from lidar_ips.sim.error_model import ErrorModel
from lidar_ips.sim.scene import Scene
from lidar_ips.sim.scenes.paper_room import paper_room
from lidar_ips.sim.scenes.workshop import workshop

SceneBuilder = Callable[[int, str, ErrorModel | None], Scene]

SCENES: dict[str, SceneBuilder] = {
    "paper-room": lambda seed, variant, em: paper_room(seed=seed, variant=variant, error_model=em),
    "workshop": lambda seed, variant, em: workshop(seed=seed, variant=variant, error_model=em),
}


def scene_names() -> list[str]:
    return sorted(SCENES)


def build_scene(
    name: str,
    seed: int = 0,
    variant: str | None = None,
    error_model: ErrorModel | None = None,
) -> Scene:
    """A built-in scene; ``SceneError`` naming the known scenes for an unknown name."""
    base, _, name_variant = name.partition(":")
    builder = SCENES.get(base.strip())
    if builder is None:
        raise SceneError(f"unknown scene {base!r}; built-in scenes: {', '.join(scene_names())}")
    chosen = variant if variant is not None else (name_variant or "nominal")
    return builder(seed, chosen, error_model)


__all__ = ["SCENES", "build_scene", "paper_room", "scene_names", "workshop"]
