"""The command-line tasks, one thin module per ``conf/task/*.yaml`` (the experiment included): each exposes
``run(cfg, tracker) -> dict[str, float]`` and leaves the work to the layers below (mostly orchestration)."""
