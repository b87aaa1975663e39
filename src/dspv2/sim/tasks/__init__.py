"""Task registry: every module in this package that defines a ``@register_task`` class is found.

``get_task("PickAndPlace")`` returns the class; :func:`task_names` lists them all. Discovery
imports each submodule once (``pkgutil``), so a new task needs no edit outside its own file.
"""

from __future__ import annotations

import importlib
import pkgutil

from dspv2.sim.tasks.base import Task, TaskStatus

_REGISTRY: dict[str, type[Task]] = {}
_discovered = False


def register_task(cls: type[Task]) -> type[Task]:
    """Class decorator: make a :class:`Task` subclass available as ``dspv2/<cls.name>-v0``."""
    if not cls.name or not cls.name.isidentifier():
        raise ValueError(
            f"task class {cls.__qualname__} needs a CamelCase identifier `name`, got {cls.name!r}"
        )
    if not cls.stages:
        raise ValueError(f"task {cls.name!r} declares no stages")
    other = _REGISTRY.get(cls.name)
    if other is not None and other.__qualname__ != cls.__qualname__:
        raise ValueError(
            f"task name {cls.name!r} registered twice ({other.__qualname__}, {cls.__qualname__})"
        )
    _REGISTRY[cls.name] = cls
    return cls


def discover() -> None:
    """Import every task module of this package (once)."""
    global _discovered
    if _discovered:
        return
    for info in pkgutil.iter_modules(__path__):
        if info.name != "base" and not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")
    _discovered = True


def task_names() -> list[str]:
    discover()
    return sorted(_REGISTRY)


def get_task(name: str) -> type[Task]:
    discover()
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; tasks: {sorted(_REGISTRY)}")
    return _REGISTRY[name]


__all__ = ["Task", "TaskStatus", "discover", "get_task", "register_task", "task_names"]
