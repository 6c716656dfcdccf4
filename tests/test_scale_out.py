"""Scale-out on this machine: the SLURM path through submitit_local (real subprocess jobs, the same pickling and
environment hand-off as SLURM) and DDP over two CPU processes (gloo), through the real CLI (`make test-slow`).

Run with ``-s`` to see the figures the README's "Scale-out" section quotes.
"""

from __future__ import annotations

import os
import pickle
import threading
import time
from pathlib import Path

import pytest
import torch
from mlflow.tracking import MlflowClient

from conftest import run_in_workspace
from synloc_exp.io import read_json, sha256_file, write_json
from synloc_exp.orchestration import stages
from synloc_exp.orchestration.stages import BUILDER, MANIFEST, StageCache

pytestmark = pytest.mark.slow

ARMS = {"C", "B1", "B2", "A1", "A2", "GT", "bbox_bottom"}


def _run_db(args, work: Path, db: Path, timeout: float) -> float:
    return run_in_workspace(args, work, timeout, db)


BATCH_KEY = {"detector": "detector.batch_size", "pose": "pose.data.batch_size"}


def _runs(db: Path) -> list:
    client = MlflowClient(f"sqlite:///{db}")
    experiment = client.get_experiment_by_name("synloc-exp")
    return client.search_runs([experiment.experiment_id], max_results=1000)


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """One data and cache folder for the DDP tests (the synthetic benchmark and crop caches are made once)."""
    return tmp_path_factory.mktemp("scale_out")


def _compose(work: Path, *overrides: str):
    from synloc_exp.orchestration.config import compose

    return compose(["scale=smoke", f"paths.data_dir={work / 'data'}", f"paths.cache_dir={work / 'cache'}", *overrides])


def _train_set(cfg, model: str):
    """The training data set and collate function of ``cfg.<model>``, as the stage's data module builds them."""
    from synloc_exp.data.sources import data_root
    from synloc_exp.orchestration.models import build_datamodule
    from synloc_exp.orchestration.specs import training_splits

    datamodule = build_datamodule(cfg, model, data_root(cfg, training_splits(cfg[model])))
    datamodule.setup("fit")
    loader = datamodule.train_dataloader()
    return loader.dataset, loader.collate_fn


def _net_vector(state: dict) -> torch.Tensor:
    keys = sorted(k for k in state if k.startswith("net.") and "running" not in k and state[k].is_floating_point())
    return torch.cat([state[k].double().flatten() for k in keys])


def _cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.dot(a, b) / (a.norm() * b.norm()))


def test_smoke_ablation_through_submitit_local(tmp_path):
    wall = _run_db(
        ["+sweeps=ablations", "scale=smoke", "hydra/launcher=local", "hydra.sweeper.max_batch_size=2"],
        tmp_path,
        tmp_path / "mlflow.db",
        timeout=1800,
    )
    runs = _runs(tmp_path / "mlflow.db")
    parents = [r for r in runs if r.info.run_name == "sweep:ablations"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent = parents[0]
    arms = {r.data.tags["experiment"]: r for r in runs if r.data.tags.get("task") == "experiment"}
    assert set(arms) == ARMS
    for name, run in arms.items():
        # The id the launching process put in the environment reached the pickled job.
        assert run.data.tags["mlflow.parentRunId"] == parent.info.run_id, name
        assert run.info.status == "FINISHED" and "test/map_locsim" in run.data.metrics, name
    # Each job was a process of its own, none of them the launcher.
    pids = {r.data.tags["synloc.pid"] for r in arms.values()}
    assert len(pids) == len(ARMS) and parent.data.tags["synloc.pid"] not in pids
    # Every job ended COMPLETED in submitit's own records.
    sweep_dir = Path(parent.data.tags["sweep_dir"])
    results = [pickle.loads(p.read_bytes()) for p in sweep_dir.glob(".submitit/*/*_result.pkl")]
    assert len(results) == len(ARMS)
    assert all(outcome == "success" and ret.status.name == "COMPLETED" for outcome, ret in results)
    # One shared cache: each model trained once, by one job, the others waiting for it or reusing it.
    training = sorted(r.data.tags["stage"] for r in runs if r.data.tags.get("stage", "").startswith("train_"))
    assert training == ["train_detector", "train_detector", "train_pose"]
    cache = tmp_path / "cache" / "stages"
    assert len(list(cache.glob(f"train_detector/*/{MANIFEST}"))) == 2
    assert len(list(cache.glob(f"train_pose/*/{MANIFEST}"))) == 1
    built = [
        s["key"]
        for p in sweep_dir.glob("*/stages.json")
        for s in read_json(p)
        if s["stage"].startswith("train_") and not s["cached"]
    ]
    assert sorted(built) == sorted({s.parent.name for s in cache.glob(f"train_*/*/{MANIFEST}")})
    assert (sweep_dir / "summary.md").is_file()
    print(f"\nsubmitit_local smoke ablation, 2 jobs at a time: {wall:.0f} s")


@pytest.mark.parametrize("model", ["detector", "pose"])
def test_ddp_on_two_cpu_processes_against_one_process_at_twice_the_batch(work, model):
    """Rank 0 alone records and writes; every rank trains on its own shard, so an epoch has the steps of one
    process at twice the batch. The weights differ by BatchNorm's per-rank statistics (README, "Scale-out")."""
    task = f"task=train_{model}"
    cfg = _compose(work, task)
    batch = int(cfg.detector.batch_size if model == "detector" else cfg.pose.data.batch_size)
    ddp_dir, one_dir = work / f"ddp_{model}", work / f"one_{model}"
    ddp_s = _run_db(
        [task, "scale=smoke", "trainer=ddp_cpu", f"hydra.run.dir={ddp_dir}"], work, work / f"ddp_{model}.db", 600
    )
    one_s = _run_db(
        [task, "scale=smoke", f"{BATCH_KEY[model]}={2 * batch}", f"hydra.run.dir={one_dir}"],
        work,
        work / f"one_{model}.db",
        600,
    )
    assert (ddp_dir / "train_ddp_process_1.log").is_file()  # Lightning did start rank 1

    # Only rank 0 logged: one run, finished, with the training and the test metrics.
    (run,) = _runs(work / f"ddp_{model}.db")
    (one,) = _runs(work / f"one_{model}.db")
    assert run.info.status == "FINISHED" and run.data.params["trainer.devices"] == "2"
    assert sorted(run.data.metrics) == sorted(one.data.metrics)  # what one process logs, the test set's included
    tested = sorted(k for k in one.data.metrics if k.startswith("test/"))
    # Only rank 0 wrote checkpoints: the files of a one-process run, nothing half-written beside them.
    assert sorted(os.listdir(ddp_dir / "checkpoints")) == sorted(os.listdir(one_dir / "checkpoints"))

    # Each rank saw its own shard: an epoch of 2 ranks x B is the steps of one process at 2B, half those at B.
    dataset, collate = _train_set(cfg, model)
    ddp_ckpt = torch.load(ddp_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    one_ckpt = torch.load(one_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ddp_ckpt["global_step"] == one_ckpt["global_step"] == len(dataset) // (2 * batch)
    assert len(dataset) // batch >= 2 * ddp_ckpt["global_step"]

    # The first step's gradient, in process: the mean of the two ranks' shard gradients (what DDP applies) is
    # the gradient of the one-process batch of 2B once BatchNorm is frozen; BatchNorm in training mode
    # normalizes each rank's B samples with their own statistics, which is the difference.
    from synloc_exp.orchestration.models import build_module
    from synloc_exp.training.sampling import EpochSampler
    from synloc_exp.training.trainer import seed_all

    def shard(replicas: int, rank: int) -> list:
        return list(EpochSampler(dataset, int(cfg.seed), replicas, rank))[: (2 * batch) // replicas]

    seed_all(cfg.seed)
    module = build_module(cfg, model)
    init = {k: v.detach().clone() for k, v in module.state_dict().items()}

    def gradient(items: list, frozen_norm: bool) -> torch.Tensor:
        module.load_state_dict(init)
        module.train()
        if frozen_norm:
            for m in module.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()
        module.zero_grad()
        batch_ = collate([dataset[i] for i in items])
        if model == "detector":
            loss = module._losses(batch_, module.net(batch_["images"]))["loss"]
        else:
            loss = module.loss(module.net(batch_["image"].float()), batch_)
        loss.backward()
        return torch.cat([p.grad.flatten() for p in module.net.parameters() if p.grad is not None]).double()

    figures = {}
    for frozen_norm in (True, False):
        full = gradient(shard(1, 0), frozen_norm)
        ddp = (gradient(shard(2, 0), frozen_norm) + gradient(shard(2, 1), frozen_norm)) / 2
        figures[frozen_norm] = (_cosine(ddp, full), float(ddp.norm() / full.norm()))
    cos_frozen, ratio_frozen = figures[True]
    assert cos_frozen > 0.999
    if model == "pose":
        # The KL loss is summed over the batch (as mmpose): each rank's gradient is that of half the batch.
        assert ratio_frozen == pytest.approx(0.5, abs=1e-3)
    else:
        # The detection loss is normalized by each rank's own target scores.
        assert ratio_frozen == pytest.approx(1.0, abs=0.1)
    assert figures[False][0] < cos_frozen  # BatchNorm's per-rank statistics are what differs

    # The trained weights: the updates of the two runs from the same initial weights.
    start = _net_vector(init)
    ddp_update = _net_vector(ddp_ckpt["state_dict"]) - start
    one_update = _net_vector(one_ckpt["state_dict"]) - start
    print(
        f"\n{model}: {len(dataset)} training samples, B={batch}: {ddp_ckpt['global_step']} steps per epoch on"
        f" 2 ranks x B and on 1 process x 2B ({len(dataset) // batch} at B); wall {ddp_s:.0f} s / {one_s:.0f} s"
        f"\n  first-step gradient, DDP mean vs one process: BatchNorm frozen cos {cos_frozen:.4f} norm ratio"
        f" {ratio_frozen:.3f}; BatchNorm training cos {figures[False][0]:.4f} norm ratio {figures[False][1]:.3f}"
        f"\n  after the epoch: update cos {_cosine(ddp_update, one_update):.3f}, norm ratio"
        f" {float(ddp_update.norm() / one_update.norm()):.3f}"
    )
    for key in tested:
        print(f"  {key}: DDP {run.data.metrics[key]:.4g}  one process {one.data.metrics[key]:.4g}")


def test_ddp_experiment_trains_on_every_rank_and_records_on_rank_zero(work):
    run_dir = work / "ddp_A1"
    wall = _run_db(
        ["+experiment=A1", "scale=smoke", "trainer=ddp_cpu", f"hydra.run.dir={run_dir}"], work, work / "ddp_A1.db", 900
    )
    assert (run_dir / "train_ddp_process_1.log").is_file()
    runs = _runs(work / "ddp_A1.db")
    (experiment,) = [r for r in runs if r.data.tags.get("task") == "experiment"]
    assert experiment.info.status == "FINISHED" and "test/map_locsim" in experiment.data.metrics
    children = sorted(r.data.tags["stage"] for r in runs if r is not experiment)
    assert children == ["train_detector", "train_pose"]
    assert all(r.data.tags["mlflow.parentRunId"] == experiment.info.run_id for r in runs if r is not experiment)
    assert all(r.info.status == "FINISHED" for r in runs)
    # One manifest per stage, intact, and no builder file left behind.
    cache = work / "cache" / "stages"
    folders = [p for p in cache.glob("*/*") if p.is_dir()]
    assert {p.parent.name for p in folders} == {"train_detector", "train_pose", "detect", "localize"}
    for folder in folders:
        assert (folder / MANIFEST).is_file() and not (folder / BUILDER).exists(), folder
        spec = read_json(folder / "spec.json")
        assert StageCache(cache).lookup(folder.parent.name, spec, repair=False) is not None, folder
    assert len([p for p in folders if p.parent.name.startswith("train_")]) == 2
    assert read_json(run_dir / "result.json")["experiment"] == "A1"
    print(f"\nA1 at smoke scale on 2 DDP ranks: {wall:.0f} s")


def test_a_rank_other_than_zero_follows_rank_zero(tmp_path, monkeypatch):
    calls = []

    def build(folder):
        calls.append(folder.name)
        return {"out": write_json(folder / "out.json", {"n": len(calls)})}, {}

    spec = {"model": "x"}
    built = StageCache(tmp_path).get_or_build("train", spec, build, job="run-0")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setattr(stages, "FOLLOW_POLL_S", 0.05)
    # A finished stage: taken from the cache, nothing built.
    again = StageCache(tmp_path).get_or_build("train", spec, build, job="run-0")
    assert again.cached and again["out"] == built["out"] and calls == [built.key]

    # Rank 0 builds it for this job: this rank runs the build too and writes no manifest.
    other = {"model": "y"}
    folder = StageCache(tmp_path).stage_dir("train", other)
    folder.mkdir()
    write_json(folder / BUILDER, {"job": "run-1"})
    result = StageCache(tmp_path).get_or_build("train", other, build, job="run-1")
    assert calls == [built.key, folder.name] and not result.outputs and not (folder / MANIFEST).exists()

    # Another job builds it: this rank waits for the manifest instead of building.
    write_json(folder / BUILDER, {"job": "someone-else"})

    def finish():  # what the other job's rank 0 does
        time.sleep(0.3)
        write_json(folder / "out.json", {"n": 0})
        write_json(
            folder / MANIFEST, {"outputs": {"out": {"path": "out.json", "sha256": sha256_file(folder / "out.json")}}}
        )
        (folder / BUILDER).unlink()

    writer = threading.Thread(target=finish)
    writer.start()
    waited = StageCache(tmp_path).get_or_build("train", other, build, job="run-1")
    writer.join()
    assert waited.cached and len(calls) == 2
