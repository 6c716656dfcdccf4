"""Hydra/OmegaConf plumbing shared by the CLI, the tests and notebooks."""

from __future__ import annotations

from collections.abc import Sequence

from omegaconf import DictConfig, OmegaConf

from synloc_exp.orchestration.paths import config_dir, default_tracking_uri, project_root
from synloc_exp.orchestration.weights import published_path


# Imported when resolved, not with this module: composing a config (every CLI start) needs no torch.
def mixed_precision() -> str:
    """The Trainer precision of ``trainer=gpu``: ``bf16-mixed`` where the GPU computes in bfloat16, else
    ``16-mixed`` (the half type of :func:`~synloc_exp.inference.detector.autocast_dtype`)."""
    import torch

    from synloc_exp.inference.detector import autocast_dtype

    return "bf16-mixed" if autocast_dtype() == torch.bfloat16 else "16-mixed"


def loader_workers() -> int:
    """Data-loader workers from this machine's cores (:func:`~synloc_exp.training.sampling.loader_workers`)."""
    from synloc_exp.training.sampling import loader_workers as from_cores

    return from_cores()


def register_resolvers() -> None:
    """Resolvers used by ``conf/paths``, ``conf/trainer`` and ``conf/scale/paper.yaml``; safe to call more
    than once. ``synloc_workers`` and ``synloc_precision`` read the machine they resolve on."""
    if not OmegaConf.has_resolver("synloc_root"):
        OmegaConf.register_new_resolver("synloc_root", lambda: str(project_root()))
    if not OmegaConf.has_resolver("synloc_tracking_uri"):
        OmegaConf.register_new_resolver("synloc_tracking_uri", default_tracking_uri)
    if not OmegaConf.has_resolver("synloc_weights"):
        OmegaConf.register_new_resolver("synloc_weights", published_path)
    if not OmegaConf.has_resolver("synloc_workers"):
        OmegaConf.register_new_resolver("synloc_workers", loader_workers)
    if not OmegaConf.has_resolver("synloc_precision"):
        OmegaConf.register_new_resolver("synloc_precision", mixed_precision)


def compose(overrides: Sequence[str] = (), return_hydra_config: bool = False) -> DictConfig:
    """Compose the project config outside the CLI (tests, notebooks)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    register_resolvers()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return hydra_compose("config", overrides=list(overrides), return_hydra_config=return_hydra_config)


def flatten(cfg: DictConfig | dict, prefix: str = "", sep: str = ".") -> dict[str, object]:
    """Nested config -> {"a.b.c": value} with lists flattened by index (MLflow params)."""
    container = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    out: dict[str, object] = {}

    def walk(node, key):
        if isinstance(node, dict):
            if not node and key:
                out[key] = "{}"
            for k, v in node.items():
                walk(v, f"{key}{sep}{k}" if key else str(k))
        elif isinstance(node, list | tuple) and any(isinstance(v, dict | list) for v in node):
            for i, v in enumerate(node):
                walk(v, f"{key}{sep}{i}")
        else:
            out[key] = node

    walk(container, prefix)
    return out
