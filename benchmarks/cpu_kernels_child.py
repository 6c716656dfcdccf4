"""Child of ``bench_cpu_kernels.py``: optimizer steps of the demo's two networks in a process whose CPU kernels
were fixed by its environment before torch loaded. Prints one JSON line: the kernels torch reports, seconds
per step of each network, and a hash of each network's weights after the steps."""

from __future__ import annotations

import hashlib
import json
import sys
import time

from synloc_exp.machine import pin_cpu_kernels

pin_cpu_kernels()

import torch  # noqa: E402
from hydra.utils import instantiate  # noqa: E402

from synloc_exp.orchestration.config import compose  # noqa: E402

STEPS = int(sys.argv[1]) if len(sys.argv) > 1 else 6


def _steps(net: torch.nn.Module, inputs: torch.Tensor, loss_fn) -> tuple[float, str]:
    """Seconds per AdamW step after one warm-up step, and the sha256 of the weights after all of them."""
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3)
    net.train()

    def step() -> None:
        loss = loss_fn(net(inputs))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step()
    start = time.perf_counter()
    for _ in range(STEPS):
        step()
    seconds = (time.perf_counter() - start) / STEPS
    digest = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in net.parameters())).hexdigest()
    return seconds, digest[:16]


def _total(out) -> torch.Tensor:
    """A loss touching every output (the figure is the kernels' speed, not the training)."""
    if isinstance(out, torch.Tensor):
        return out.float().square().mean()
    if isinstance(out, dict):
        out = list(out.values())
    return sum(_total(o) for o in out)


def main() -> None:
    torch.manual_seed(0)
    cfg = compose([])
    detector = instantiate(cfg.detector.net)
    side = int(cfg.detector.input_size)
    det_s, det_hash = _steps(detector, torch.rand(int(cfg.detector.batch_size), 3, side, side) * 255, _total)
    torch.manual_seed(0)
    pose = instantiate(cfg.pose.net)
    w, h = (int(v) for v in cfg.pose.input_size)
    pose_s, pose_hash = _steps(pose, torch.rand(int(cfg.pose.data.batch_size), 3, h, w) * 255, _total)
    print(
        json.dumps(
            {
                "capability": torch.backends.cpu.get_cpu_capability(),
                "threads": torch.get_num_threads(),
                "detector_s": det_s,
                "detector_hash": det_hash,
                "pose_s": pose_s,
                "pose_hash": pose_hash,
            }
        )
    )


if __name__ == "__main__":
    main()
