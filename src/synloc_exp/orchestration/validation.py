"""The composed config checked before any work: every bad key at once, named by its dotted key.

Hydra composes whatever it is given (the config groups are plain yaml, not structured configs), so a bad value
surfaces only where it is used: ``tiling.delta=-5`` in BAAT after both models trained, ``seed=abc`` as a string
formatting error, ``detector.epochs=abc`` inside Lightning. :data:`RULES` states what each key allows, once;
:func:`validate_config` raises one :class:`ConfigError` listing every key that breaks its rule, e.g.
``config key 'tiling.delta': expected a non-negative number, got -5``. A key missing from the config (a task
without that group) is not checked. The choices are the constants of the code that reads the key.

A model a task trains (:func:`trained_models`) that starts from published weights needs that file before any
work: a missing ``<model>.init_checkpoint`` is reported with the model-zoo page and the ``task=fetch_weights``
command that downloads it (:mod:`~synloc_exp.orchestration.weights`).

A detector whose network comes with an optional extra (YOLO26: `[yolo26]`, ultralytics) is reported when the
extra is not installed, with its install command.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, get_args

from lightning.fabric.plugins.precision.precision import _PRECISION_INPUT
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

from synloc_exp.evaluation.claims import Claim, ClaimError, parse_claims
from synloc_exp.inference.localizer import POSITIONS, SCORE_MODES, STRATEGIES, TilingSettings
from synloc_exp.models.rtmpose import STAGE_OF_STRIDE
from synloc_exp.models.simcc import DECODE_MODES, FLIP_MODES
from synloc_exp.models.yolo26 import YOLO26, missing_extra_message, ultralytics_available
from synloc_exp.orchestration.specs import needs_detector, needs_pose
from synloc_exp.orchestration.weights import INIT_KEY, missing_message
from synloc_exp.tiling import MERGE_METHODS, MERGE_METRICS
from synloc_exp.training.detector.window_cache import DOMAINS, PIXELS

log = logging.getLogger(__name__)

# Every value ``Trainer(precision=...)`` accepts (ints, strings and the legacy aliases), from Lightning itself.
PRECISIONS = tuple(value for literal in get_args(_PRECISION_INPUT) for value in get_args(literal))
TIMEDELTA_KEYS = ("weeks", "days", "hours", "minutes", "seconds", "milliseconds", "microseconds")


class ConfigError(ValueError):
    """A composed config that cannot run; ``problems`` holds one line per bad key (the message joins them)."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


@dataclass(frozen=True)
class Check:
    """What a value must be: ``accepts(value)`` on the resolved plain value, ``expected`` for the message."""

    expected: str
    accepts: Callable[[Any], bool]

    def __or__(self, other: Check) -> Check:
        return Check(f"{self.expected} or {other.expected}", lambda v: self.accepts(v) or other.accepts(v))


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def integer(minimum: int | None = None, multiple_of: int | None = None) -> Check:
    """An int (never a bool or a float) ``>= minimum``, a multiple of ``multiple_of``."""
    expected = {None: "an int", 0: "a non-negative int", 1: "a positive int"}.get(minimum, f"an int >= {minimum}")
    if multiple_of:
        expected += f" multiple of {multiple_of}"
    return Check(
        expected,
        lambda v: _is_int(v) and (minimum is None or v >= minimum) and (not multiple_of or v % multiple_of == 0),
    )


def number(low: float | None = None, high: float | None = None, low_open: bool = False, high_open: bool = False):
    """A finite int or float in the interval from ``low`` to ``high`` (closed unless ``*_open``)."""
    if high is not None:
        expected = f"a number in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    elif low == 0:
        expected = "a positive number" if low_open else "a non-negative number"
    else:
        expected = "a number"

    def accepts(v) -> bool:
        if not _is_number(v):
            return False
        above = low is None or (v > low if low_open else v >= low)
        below = high is None or (v < high if high_open else v <= high)
        return above and below

    return Check(expected, accepts)


def one_of(choices: Sequence, ignore_case: bool = False) -> Check:
    """One of ``choices``, of the same type (``16`` is not ``16.0``); strings case-blind with ``ignore_case``."""

    def same(v, choice) -> bool:
        if ignore_case and isinstance(v, str) and isinstance(choice, str):
            return v.lower() == choice.lower()
        return type(v) is type(choice) and v == choice

    expected = repr(choices[0]) if len(choices) == 1 else "one of " + ", ".join(map(repr, choices))
    return Check(expected, lambda v: any(same(v, choice) for choice in choices))


def pair(each: Check) -> Check:
    """A ``[width, height]`` list whose two values pass ``each``."""
    return Check(
        f"a [width, height] pair, each {each.expected}",
        lambda v: isinstance(v, list | tuple) and len(v) == 2 and all(each.accepts(x) for x in v),
    )


def _torch_device(value) -> bool:
    import torch

    if not isinstance(value, str | int) or isinstance(value, bool):
        return False
    try:
        torch.device(value)
    except (RuntimeError, ValueError):
        return False
    return True


NULL = Check("null", lambda v: v is None)
BOOL = Check("true or false", lambda v: isinstance(v, bool))
PATH = Check("a file path", lambda v: isinstance(v, str) and v != "")
PROBABILITY = number(0, 1)
RATIO = number(0, 1, high_open=True)
POSITIVE_INT = integer(1)
DEVICE = Check("a torch device ('cpu', 'cuda', 'cuda:1', ...)", _torch_device)
ANNOTATION_FILES = Check(
    "a map of split names to file names under annotations/ (e.g. {challenge: challenge_public.json})",
    lambda v: (
        isinstance(v, dict)
        and all(isinstance(f, str) and f.endswith(".json") and Path(f).name == f for f in v.values())
    ),
)
# What Lightning's Timer takes as ``Trainer(max_time=...)``: "DD:HH:MM:SS" or a dict of timedelta arguments.
MAX_TIME = Check(
    "a duration 'DD:HH:MM:SS' or a map such as {hours: 20}",
    lambda v: (
        (isinstance(v, str) and re.fullmatch(r"\d+:\d\d:\d\d:\d\d", v.strip()) is not None)
        or (
            isinstance(v, dict)
            and bool(v)
            and all(k in TIMEDELTA_KEYS and _is_number(x) and x >= 0 for k, x in v.items())
        )
    ),
)

# Dotted key -> what its value must be. Where code reads the key, the allowed values are that code's.
RULES: dict[str, Check] = {
    "seed": integer(),
    # The SAHI grid (detector training crops and the sahi/baat windows): sahi_grid.
    "grid.slice_size": POSITIVE_INT,
    "grid.overlap": RATIO,
    # TilingSettings and the tiling functions it drives.
    "tiling.strategy": one_of(STRATEGIES),
    "tiling.slice_size": POSITIVE_INT,
    "tiling.overlap": RATIO,
    "tiling.full_frame_pass": BOOL,
    "tiling.coarse_score": PROBABILITY,
    "tiling.steer_threshold": PROBABILITY | NULL,
    "tiling.delta": number(0),  # BAAT's margin in pixels; a negative one can grow windows forever
    "tiling.max_iter": integer(0),  # 0 rounds: BAAT keeps the SAHI grid
    "tiling.merge_method": one_of(MERGE_METHODS, ignore_case=True),  # merge_detections lower-cases both
    "tiling.merge_metric": one_of(MERGE_METRICS, ignore_case=True),
    "tiling.merge_threshold": PROBABILITY,
    "tiling.score_threshold": PROBABILITY,
    "tiling.max_detections": POSITIVE_INT,
    # The localizer around the tiling.
    "pipeline.position": one_of(POSITIONS),
    "pipeline.score_mode": one_of(SCORE_MODES),
    "pipeline.frames_per_batch": POSITIVE_INT,
    "pipeline.num_workers": integer(0),
    "pipeline.detector_batch_size": POSITIVE_INT,
    "pipeline.pose_batch_size": POSITIVE_INT,
    "pipeline.device": DEVICE,
    "pipeline.autocast": BOOL,
    # The detector: its letterbox input must divide by the largest stride, 32.
    "detector.train_domain": one_of(DOMAINS),
    "detector.input_size": integer(1, multiple_of=32),
    "detector.epochs": POSITIVE_INT,
    "detector.batch_size": POSITIVE_INT,
    "detector.num_threads": POSITIVE_INT | NULL,
    "detector.trainer.max_epochs": POSITIVE_INT,
    "detector.inference.nms_iou_threshold": PROBABILITY,
    "detector.inference.max_detections": POSITIVE_INT,
    "detector.init_checkpoint": PATH | NULL,
    "detector.data.val_max_frames": POSITIVE_INT | NULL,
    "detector.data.pixels": one_of(PIXELS),
    "detector.data.zoom_prob": PROBABILITY,
    # Zoom 1 is the whole frame fit to the input (WindowDataset); below 1 is scale_range's business.
    "detector.data.zoom_range": Check(
        "a [low, high] pair with 1 <= low <= high",
        lambda v: isinstance(v, list) and len(v) == 2 and all(map(_is_number, v)) and 1 <= v[0] <= v[1],
    ),
    # The pose model: RTMPose builds for sides that are multiples of 16 (mmpose ships multiples of 32).
    "pose.input_size": pair(integer(1, multiple_of=16)),
    "pose.sigma": pair(number(0, low_open=True)) | NULL,
    "pose.num_threads": POSITIVE_INT | NULL,
    "pose.init_checkpoint": PATH | NULL,
    "pose.init_input_size": pair(integer(1, multiple_of=32)) | NULL,  # the loader maps stride-32 features
    "pose.net.feature_stride": one_of(sorted(STAGE_OF_STRIDE)),
    "pose.inference.decode": one_of(DECODE_MODES),
    "pose.inference.decode_beta": number(0, low_open=True),
    "pose.inference.flip_mode": one_of(FLIP_MODES),
    "pose.data.batch_size": POSITIVE_INT,
    "pose.data.cache_workers": integer(0) | NULL,  # None: from the cores (cache_worker_count)
    "pose.trainer.max_epochs": POSITIVE_INT,
    # Early stopping after that many validation rounds without improvement (build_trainer).
    "pose.early_stopping.patience": POSITIVE_INT | NULL,
    "detector.early_stopping.patience": POSITIVE_INT | NULL,
    # Lightning and the data.
    "trainer.precision": one_of(PRECISIONS),
    "trainer.max_time": MAX_TIME | NULL,
    "data.scale": one_of(["auto"]) | number(0, low_open=True),
    "data.width": POSITIVE_INT,
    "data.height": POSITIVE_INT,
    "data.annotation_files": ANNOTATION_FILES,
    "data.release.layout": BOOL,
    "data.release.zips": BOOL,
    "data.release.frames": one_of(["full", "half"]),
    "data.release.mini": integer(0),
    # The paired bootstrap behind the claims' verdicts (BootstrapSettings).
    "bootstrap.enabled": BOOL,
    "bootstrap.split": Check("a split name", lambda v: isinstance(v, str) and v != ""),
    "bootstrap.resamples": POSITIVE_INT,
    "bootstrap.seed": integer(0),
    "bootstrap.level": number(0, 1, low_open=True, high_open=True),
}

# Nodes passed whole as keyword arguments: any other key would fail in the constructor, at run time.
CLOSED_NODES: dict[str, tuple[str, ...]] = {
    "tiling": tuple(f.name for f in fields(TilingSettings)),
}

_ABSENT = object()


def _plain(value):
    return OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig | ListConfig) else value


def _source(cfg: DictConfig, key: str) -> str:
    """`` (${...})`` when ``key`` is an interpolation, so the message shows where its value came from."""
    parent_key, _, leaf = key.rpartition(".")
    # Only the message's decoration: a parent that fails to resolve is reported through the key itself.
    with contextlib.suppress(Exception):
        parent = OmegaConf.select(cfg, parent_key) if parent_key else cfg
        if isinstance(parent, DictConfig) and OmegaConf.is_interpolation(parent, leaf):
            return f" ({OmegaConf.to_container(parent, resolve=False)[leaf]})"
    return ""


def _problem(cfg: DictConfig, key: str, check: Check) -> str | None:
    """The line describing what is wrong with ``key``, or None when it passes (or is absent)."""
    try:
        value = _plain(OmegaConf.select(cfg, key, default=_ABSENT, throw_on_missing=True))
    except MissingMandatoryValue:
        return f"config key '{key}': expected {check.expected}, got ??? (a mandatory value that was never set)"
    except Exception as err:  # a resolver may raise anything: it becomes a line of the report
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        return f"config key '{key}'{_source(cfg, key)}: cannot be resolved ({reason})"
    if value is _ABSENT or check.accepts(value):
        return None
    return f"config key '{key}'{_source(cfg, key)}: expected {check.expected}, got {value!r}"


def config_problems(cfg: DictConfig) -> list[str]:
    """One line per key of ``cfg`` that breaks :data:`RULES` or is unknown to a :data:`CLOSED_NODES` node."""
    problems = [line for key, check in RULES.items() if (line := _problem(cfg, key, check)) is not None]
    for node_key, allowed in CLOSED_NODES.items():
        node = cfg.get(node_key) if isinstance(cfg, DictConfig) else None
        if isinstance(node, DictConfig):
            problems += [
                f"config key '{node_key}.{key}': unknown key, expected one of {', '.join(allowed)}"
                for key in node.keys()
                if key not in allowed
            ]
    return problems


def claims_source(cfg: DictConfig) -> str:
    """How messages name the claims: their file (``conf/claims/<choice>.yaml``), else the config key."""
    choice = OmegaConf.select(cfg, "hydra.runtime.choices.claims", default=None)
    if choice is None:
        from hydra.core.hydra_config import HydraConfig

        choice = HydraConfig.get().runtime.choices.get("claims") if HydraConfig.initialized() else None
    return f"conf/claims/{choice}.yaml" if choice else "config key 'claims'"


def config_claims(cfg: DictConfig) -> tuple[Claim, ...]:
    """The claims of ``cfg.claims``, validated (:func:`~synloc_exp.evaluation.claims.parse_claims`)."""
    data = cfg.get("claims")
    return parse_claims(OmegaConf.to_container(data, resolve=True) if data is not None else None, claims_source(cfg))


def claims_problems(cfg: DictConfig) -> list[str]:
    """One line per bad field of the claims (``claims``), naming their file and the claim's id."""
    try:
        config_claims(cfg)
    except ClaimError as err:
        return err.problems
    return []


def detector_problems(cfg: DictConfig) -> list[str]:
    """A zoom (``detector.data.zoom_prob`` > 0) of whole frames without the frames' native pixels to cut it from
    (the crops of ``train_domain: sahi_crops`` are never zoomed)."""
    data = OmegaConf.select(cfg, "detector.data", default=None)
    if not isinstance(data, DictConfig) or OmegaConf.select(cfg, "detector.train_domain", default=None) != "full":
        return []
    zoom, pixels = data.get("zoom_prob", 0.0), data.get("pixels", "cache")
    if not _is_number(zoom) or zoom <= 0 or pixels == "frames":
        return []
    return [
        f"config key 'detector.data.pixels': expected 'frames' with detector.data.zoom_prob={zoom} (the zoom cuts "
        f"the frames' native pixels), got {pixels!r}"
    ]


def _task_name(cfg: DictConfig) -> str | None:
    task = cfg.get("task")
    return task.get("name") if isinstance(task, DictConfig) else None


def trained_models(cfg: DictConfig) -> list[str]:
    """The models (``detector``, ``pose``) the task trains, or may train through the stage cache: the training
    tasks their own, an experiment every model it needs, ``localize`` the same unless given every checkpoint it
    needs (as :func:`~synloc_exp.tasks.localize.checkpoints` does)."""
    name = _task_name(cfg)
    if name in ("train_detector", "train_pose"):
        return [name.removeprefix("train_")]
    if name not in ("experiment", "localize"):
        return []
    needed = [model for model, needs in (("detector", needs_detector), ("pose", needs_pose)) if needs(cfg)]
    if name == "localize" and all(cfg.task.get(f"{model}_checkpoint") for model in needed):
        return []
    return needed


def weights_problems(cfg: DictConfig) -> list[str]:
    """One line per model the task trains whose ``init_checkpoint`` names a file that does not exist."""
    problems = []
    for model in trained_models(cfg):
        path = cfg[model].get(INIT_KEY)
        if isinstance(path, str) and path and not Path(path).is_file():
            problems.append(
                missing_message(f"{model}.{INIT_KEY}", Path(path), OmegaConf.select(cfg, "paths.weights_dir"))
            )
    return problems


# The `_target_` of a YOLO26 detector network, which needs the `[yolo26]` extra.
YOLO26_TARGET = f"{YOLO26.__module__}.{YOLO26.__qualname__}"


def extras_problems(cfg: DictConfig) -> list[str]:
    """A YOLO26 detector the task builds without the `[yolo26]` extra installed; one it trains from a file that is
    no ultralytics checkpoint (an mmdet ``.pth`` given by hand)."""
    if OmegaConf.select(cfg, "detector.net._target_", default=None) != YOLO26_TARGET:
        return []
    name = _task_name(cfg)
    problems = []
    builds = name == "train_detector" or (name in ("experiment", "localize") and needs_detector(cfg))
    if builds and not ultralytics_available():
        problems.append(f"config key 'detector.net._target_': {YOLO26_TARGET}: {missing_extra_message()}")
    start = cfg.detector.get(INIT_KEY)
    if "detector" in trained_models(cfg) and isinstance(start, str) and start and Path(start).suffix != ".pt":
        problems.append(
            f"config key 'detector.{INIT_KEY}': a YOLO26 starts from an ultralytics checkpoint (a .pt such as "
            f"yolo26l.pt), got {start!r}; set it to that file or to null"
        )
    return problems


def protocol_problems(cfg: DictConfig) -> list[str]:
    """An experiment whose threshold split is not among the splits it localizes."""
    if _task_name(cfg) != "experiment":
        return []
    task = cfg.task
    if task.threshold_split in task.splits:
        return []
    return [
        f"config key 'task.threshold_split': expected one of task.splits {list(task.splits)}, "
        f"got {task.threshold_split!r}"
    ]


_PARENT_KEY = re.compile(r"^\$\{\.\.([\w.]+)\}$")


def command_line_overrides() -> list[str] | None:
    """The overrides of the running Hydra app (``HydraConfig.get().overrides.task``); None outside one."""
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else None


def _winner(cfg: DictConfig, model: str, key: str) -> str:
    """The key that decides ``<model>.trainer.<key>``: itself, or the model-node key it interpolates."""
    raw = OmegaConf.to_container(cfg[model].trainer, resolve=False).get(key)
    match = _PARENT_KEY.match(raw) if isinstance(raw, str) else None
    return f"{model}.{match.group(1)}" if match else f"{model}.trainer.{key}"


def override_problems(cfg: DictConfig, overrides: Sequence[str]) -> list[str]:
    """A ``trainer.<key>`` override that the ``trainer`` node of the models the task trains replaces (their
    recipes set epochs, clipping ... per stage, :func:`~synloc_exp.training.trainer.trainer_config`): an error
    when it reaches no model, a warning naming the winning keys when it reaches only some."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    models = trained_models(cfg)
    problems = []
    for override in OverridesParser.create().parse_overrides(list(overrides)):
        key = override.key_or_group
        if override.is_delete() or override.package is not None or not key.startswith("trainer."):
            continue
        leaf = key.removeprefix("trainer.")
        winners = [
            _winner(cfg, model, leaf)
            for model in models
            if isinstance(cfg[model].get("trainer"), DictConfig) and leaf in cfg[model].trainer
        ]
        if not winners:
            continue
        text = override.input_line or key
        if len(winners) == len(models):
            problems.append(
                f"override '{text}' has no effect: {' and '.join(winners)} replace it for every model this task "
                f"trains; set {' and '.join(winners)} instead"
            )
        else:
            log.warning("override '%s' does not reach %s, which sets its own value", text, " and ".join(winners))
    return problems


def validate_config(cfg: DictConfig, overrides: Sequence[str] | None = None) -> None:
    """Raise :class:`ConfigError` naming every bad key, its value and what it allows, every missing starting
    weights file, and every override another config node replaces (``overrides``: the command line's by
    default); None when all is well."""
    problems = config_problems(cfg)
    overrides = command_line_overrides() if overrides is None else overrides
    with contextlib.suppress(Exception):
        problems += override_problems(cfg, overrides or [])
    with contextlib.suppress(Exception):
        problems += protocol_problems(cfg)
    with contextlib.suppress(Exception):
        problems += detector_problems(cfg)
    with contextlib.suppress(Exception):
        problems += claims_problems(cfg)
    # A value this check reads that cannot be resolved (the tiling, the pipeline, a path) is a line above already.
    with contextlib.suppress(Exception):
        problems += weights_problems(cfg)
    with contextlib.suppress(Exception):
        problems += extras_problems(cfg)
    if problems:
        raise ConfigError(problems)
