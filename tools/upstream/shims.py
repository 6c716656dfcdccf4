"""Stand-ins that let mmpose 1.3.2 and mmdet 3.3.0 import in the side environment of ``make upstream-venv``.

Run by the side venv's Python only (never imported by the project). ``install()`` must run before mmdet or
mmpose is imported:

- ``mmcv-lite`` has no compiled ``mmcv._ext``, so ``mmcv.ops`` cannot import; building and running RTMPose
  and RTMDet calls none of its operators, so a module that hands out named placeholders is enough for the
  ``from mmcv.ops import ...`` lines at import time. Calling a placeholder raises.
- mmpose imports ``xtcocotools``, whose wheel needs numpy < 2; the COCO API is not used to build models, so
  pycocotools (from the project venv) stands in for it.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types


def _placeholder(module: str, name: str):
    def call(*args, **kwargs):
        raise RuntimeError(f"{module}.{name} is a stand-in (mmcv-lite has no compiled ops)")

    return type(name, (), {"__init__": call, "__call__": call, "__module__": module})


class _NamesOnly(types.ModuleType):
    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        value = _placeholder(self.__name__, name)
        setattr(self, name, value)
        return value


class _OpsFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Answers every import of ``mmcv.ops`` and its submodules with a names-only module."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname == "mmcv.ops" or fullname.startswith("mmcv.ops."):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _NamesOnly(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module) -> None:
        return None


def install() -> None:
    """Put the stand-ins into ``sys.modules`` and the import system (idempotent)."""
    if not any(isinstance(finder, _OpsFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, _OpsFinder())
    if "xtcocotools" not in sys.modules:
        import pycocotools
        import pycocotools.coco
        import pycocotools.cocoeval
        import pycocotools.mask

        sys.modules["xtcocotools"] = pycocotools
        sys.modules["xtcocotools.coco"] = pycocotools.coco
        sys.modules["xtcocotools.cocoeval"] = pycocotools.cocoeval
        sys.modules["xtcocotools.mask"] = pycocotools.mask
