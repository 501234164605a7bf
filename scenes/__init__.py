"""The ground-truth scenes shipped with vsplan (a copy of ``shared/scenes``).

A scene (format: ``docs/scene-format.md``) holds what a camera sees *and* the truth behind
it.  The planner must only ever see ``camera``, ``initial``, ``desired``, ``plane`` and
``occlusions``; the truth (``points``, ``initial_pose``) is for tests and simulation.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

#: The fields of a scene that a planner may read (everything else is ground truth).
PLANNER_FIELDS = ("camera", "initial", "desired", "plane", "occlusions")
#: The kinds of ``vsplan scenes generate`` (``vsplan.scenes.generator``).
GENERATOR_KINDS = ("mixed", "hard", "occlusion")


def names() -> list[str]:
    """Names of the shipped scenes, sorted."""
    root = resources.files(__name__)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json"))


def load(name_or_path: str | Path) -> dict[str, Any]:
    """Load a shipped scene by name (``"paper-like"``) or any scene file by path."""
    path = Path(name_or_path)
    if path.suffix == ".json" and path.exists():
        return json.loads(path.read_text())
    text = resources.files(__name__).joinpath(f"{name_or_path}.json").read_text()
    return json.loads(text)


def planner_view(scene: dict[str, Any]) -> dict[str, Any]:
    """Only the fields of ``scene`` a planner may read (see ``PLANNER_FIELDS``)."""
    return {k: scene[k] for k in PLANNER_FIELDS if k in scene}
