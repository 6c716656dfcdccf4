"""Where the project lives: its root, its config folder and its default tracking database.

The root is found from the package location (an editable install inside the repository) or from
``SYNLOC_EXP_ROOT``; never from the working directory, so a run resolves the same from anywhere.
"""

from __future__ import annotations

import os
from functools import cache
from pathlib import Path

ROOT_ENV = "SYNLOC_EXP_ROOT"


@cache
def project_root() -> Path:
    """The folder holding ``conf/`` (and, in a checkout, ``pyproject.toml``)."""
    if os.environ.get(ROOT_ENV):
        root = Path(os.environ[ROOT_ENV]).expanduser().resolve()
        if not (root / "conf" / "config.yaml").is_file():
            raise FileNotFoundError(f"{ROOT_ENV}={root} has no conf/config.yaml")
        return root
    for parent in Path(__file__).resolve().parents:
        if (parent / "conf" / "config.yaml").is_file() and (parent / "pyproject.toml").is_file():
            return parent
    raise FileNotFoundError(
        "cannot find the synloc-exp project root (a folder with conf/config.yaml and pyproject.toml above "
        f"{Path(__file__).resolve()}); install the checkout with `make install` or set {ROOT_ENV}"
    )


def config_dir() -> Path:
    return project_root() / "conf"


def default_tracking_uri(root: str | os.PathLike | None = None) -> str:
    """``MLFLOW_TRACKING_URI`` if set, else ``sqlite:///<root>/mlflow.db`` (an absolute path)."""
    if os.environ.get("MLFLOW_TRACKING_URI"):
        return os.environ["MLFLOW_TRACKING_URI"]
    base = Path(root) if root else project_root()
    return f"sqlite:///{base.resolve() / 'mlflow.db'}"
