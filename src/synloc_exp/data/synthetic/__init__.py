"""The embedded default benchmark: procedural SynLoc frames in the exact released format.

``arenas`` (pitch, camera and lens of each arena), ``render`` (people and scenery drawn through the camera
model) and ``build`` (scenes, ``generate`` and the cached ``ensure_dataset``). May import
:mod:`synloc_exp.data`'s format, :mod:`synloc_exp.geometry` and :mod:`synloc_exp.io`.
"""

from synloc_exp.data.synthetic.build import (
    DEFAULT_ARENA_SPLITS,
    GENERATOR_VERSION,
    MANIFEST,
    SPLITS,
    SceneSettings,
    dataset_root,
    encode_jpeg,
    ensure_dataset,
    frame_seed,
    generate,
    generation_settings,
    render_frame,
)

__all__ = [
    "DEFAULT_ARENA_SPLITS",
    "GENERATOR_VERSION",
    "MANIFEST",
    "SPLITS",
    "SceneSettings",
    "dataset_root",
    "encode_jpeg",
    "ensure_dataset",
    "frame_seed",
    "generate",
    "generation_settings",
    "render_frame",
]
