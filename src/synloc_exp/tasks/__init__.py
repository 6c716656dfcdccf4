"""One module per task; each exposes ``run(cfg, tracker) -> dict[str, float]`` named by ``conf/task/*.yaml``."""
