"""The package's shape: layers that import downwards only (import-linter, `make lint`), no import cycle at any
depth (function-level imports included), and every package saying what it may import."""

from __future__ import annotations

import importlib
import pkgutil
import tomllib
from pathlib import Path

import pytest

import synloc_exp

grimp = pytest.importorskip("grimp")
nx = pytest.importorskip("networkx")

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def _layers() -> list[set[str]]:
    contracts = tomllib.loads(PYPROJECT.read_text())["tool"]["importlinter"]["contracts"]
    (layers,) = [c["layers"] for c in contracts if c["type"] == "layers"]
    return [{name.strip() for name in layer.split("|")} for layer in layers]


def _import_graph():
    graph = grimp.build_graph("synloc_exp")
    edges = nx.DiGraph()
    for module in graph.modules:
        for imported in graph.find_modules_directly_imported_by(module):
            edges.add_edge(module, imported)
    return graph, edges


def test_no_import_cycle_between_modules():
    _, edges = _import_graph()
    assert list(nx.simple_cycles(edges)) == []


def test_every_top_level_module_is_in_a_layer_of_the_contract():
    top = {f"synloc_exp.{m.name}" for m in pkgutil.iter_modules(synloc_exp.__path__)}
    assert top == set().union(*_layers())


def test_no_layer_imports_a_layer_above_it():
    """The same rule as the import-linter contract, checked here on the module graph."""
    graph, _ = _import_graph()
    rank = {name: i for i, layer in enumerate(_layers()) for name in layer}

    def layer_of(module: str) -> str:
        parts = module.split(".")
        return ".".join(parts[:2])

    upward = [
        (m, i)
        for m in graph.modules
        for i in graph.find_modules_directly_imported_by(m)
        if layer_of(m) in rank and layer_of(i) in rank and rank[layer_of(i)] < rank[layer_of(m)]
    ]
    assert upward == []


@pytest.mark.parametrize(
    "package", sorted(m.name for m in pkgutil.walk_packages(synloc_exp.__path__, "synloc_exp.") if m.ispkg)
)
def test_each_package_says_what_lives_there(package):
    doc = importlib.import_module(package).__doc__
    assert doc and len(doc.split()) >= 8, f"{package} needs a docstring saying what lives there"


@pytest.mark.parametrize(
    "module, name",
    [
        ("synloc_exp.geometry", "ray_cast_to_ground"),
        ("synloc_exp.geometry", "project_to_image"),
        ("synloc_exp.geometry", "camera_from_lens"),
        ("synloc_exp.tiling", "sahi_grid"),
        ("synloc_exp.tiling", "baat_windows"),
        ("synloc_exp.data.synthetic", "generate"),
        ("synloc_exp.evaluation", "evaluate_locsim"),
        ("synloc_exp.evaluation", "evaluate_boxes"),
        ("synloc_exp.evaluation", "evaluate"),
    ],
)
def test_the_documented_api_keeps_its_import_paths(module, name):
    assert callable(getattr(importlib.import_module(module), name))
