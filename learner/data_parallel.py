"""Data-parallel training on Ray Train (``[data_parallel] workers`` > 1).

Ray Train's ``TorchTrainer`` starts the workers as one torch.distributed group (gloo on CPUs, NCCL on
GPUs). Rank 0 runs the whole loop of ``learner.run`` (evaluator, controller, checkpoints, run files)
exactly as the driver does in a one-process run; its trainer tells the other ranks what to do before each
round over a command channel, and they only follow: each trains its part of every batch while DDP
averages the gradients. Checkpoints hold the plain module, so resume, ``evaluator.main`` and the reports
are those of a one-process run, and a run may resume with another number of workers.

Every rank draws the step's whole batch (a pure function of seed and step, ``common.data.source``) and
keeps its own part, so the batches are exactly those of one worker at the same ``trainer.batch_size``;
the price is that each rank assembles the whole batch. Each part's loss is scaled by its share of the
batch, which makes the averaged gradient that of the whole batch's mean even where the parts differ by a
sample.

The run directory and the shards must be at paths that the driver and every worker see (on a cluster,
the shared filesystem); rank 0 writes the run directory and serves the metrics endpoint on its node.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import shutil
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from common.config import from_dict
from common.run_files import RunFiles
from learner.config import RunConfig
from learner.trainer import Trainer

# Followers wait on the channel while rank 0 waits for evaluations at a stage's budget, which on a
# soft-body task can take longer than torch's default 30 minutes.
COMMAND_TIMEOUT = datetime.timedelta(days=7)
STOP_POLL_SECONDS = 1.0


class CommandChannel:
    """Rank 0's orders to the other ranks, on a gloo group of its own (collective: every rank builds it)."""

    def __init__(self) -> None:
        self.rank = dist.get_rank()
        self.world = dist.get_world_size()
        self.group = dist.new_group(backend="gloo", timeout=COMMAND_TIMEOUT)

    def send(self, *command: Any) -> None:
        dist.broadcast_object_list([command], src=0, group=self.group)

    def receive(self) -> tuple:
        box: list[Any] = [None]
        dist.broadcast_object_list(box, src=0, group=self.group)
        return box[0]


def _to_cpu(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {key: _to_cpu(inner) for key, inner in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_to_cpu(inner) for inner in value)
    return value


class DataParallelTrainer(Trainer):
    """A Trainer that is one rank of a DDP group; ``join`` makes it one. Rank 0 is driven by the run loop
    like any trainer, the other ranks by ``follow``."""

    def join(self, channel: CommandChannel) -> DataParallelTrainer:
        """Wrap the policy in DDP (a collective that checks every rank built the same network)."""
        self.channel = channel
        self.rank, self.world = channel.rank, channel.world
        device_ids = [self.device] if self.device.type == "cuda" else None
        # The state encoder's buffers are fitted once and synced with the weights, not every forward.
        replica = DistributedDataParallel(self.policy, device_ids=device_ids, forward_sync_buffers=False)
        self.train_forward = torch.compile(replica) if self.config.compile else replica
        if self.rank != 0:
            self.averaged = None  # only rank 0 validates, hands versions out and saves the average
        self.out_of_sync = True
        return self

    def part_bounds(self, batch_size: int) -> tuple[int, int]:
        return self.rank * batch_size // self.world, (self.rank + 1) * batch_size // self.world

    def step_batch(self) -> tuple[dict[str, np.ndarray], float]:
        whole = self.source.train_batch(self.batch_size, self.step)
        low, high = self.part_bounds(self.batch_size)
        share = (high - low) * self.world / self.batch_size
        return {key: value[low:high] for key, value in whole.items()}, share

    def round_loss(self, loss_sum: torch.Tensor) -> float:
        dist.all_reduce(loss_sum)
        return loss_sum.item() / (self.world * self.updates_per_round)

    def train_updates(self) -> float:
        if self.rank == 0:
            if self.out_of_sync:
                self.channel.send("sync", self.shared_state())
                self.out_of_sync = False
            self.channel.send("round", self.step, self.batch_size, self.updates_per_round)
        return super().train_updates()

    def shared_state(self) -> dict[str, Any]:
        """What the other ranks need to continue from rank 0's weights and optimizer."""
        return {"model": _to_cpu(self.policy.state_dict()), "optimizer": _to_cpu(self.optimizer.state_dict()),
                "stage": self.stage}

    def take_shared_state(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])  # replaces its whole state, as after a reset
        self.stage = state["stage"]

    def set_stage(self, stage: int, batch_size: int, updates_per_round: int, reset_optimizer: bool) -> None:
        if batch_size < self.world:
            raise ValueError(f"stage {stage}'s batch of {batch_size} cannot be split over {self.world} "
                             "data-parallel workers")
        super().set_stage(stage, batch_size, updates_per_round, reset_optimizer)
        self.out_of_sync = True

    def load_weights(self, path: str | Path, optimizer: bool = True) -> None:
        super().load_weights(path, optimizer)
        self.out_of_sync = True

    def follow(self) -> None:
        """Carry out rank 0's orders until it says stop."""
        while True:
            kind, *arguments = self.channel.receive()
            if kind == "stop":
                return
            if kind == "sync":
                self.take_shared_state(arguments[0])
            elif kind == "round":
                self.step, self.batch_size, self.updates_per_round = arguments
                self.train_updates()
            else:
                raise RuntimeError(f"unknown data-parallel command {kind!r}")


class _StopRequest:
    """Holds the driver's Ctrl-C / SIGTERM for rank 0, which polls it between rounds."""

    def __init__(self) -> None:
        self.signal_name: str | None = None

    def request(self, signal_name: str) -> None:
        self.signal_name = signal_name

    def requested(self) -> str | None:
        return self.signal_name


def _watch_stop_requests(stop_request, run, finished: threading.Event) -> None:
    import ray

    while not finished.wait(STOP_POLL_SECONDS):
        signal_name = ray.get(stop_request.requested.remote())
        if signal_name:
            run.stop_after_round(signal_name)
            return


def _lead(config: RunConfig, setup: dict[str, Any], channel: CommandChannel, device: str) -> None:
    from common import metrics
    from learner.run import Run, new_or_resumed_trainer

    run_dir = Path(setup["run_dir"])
    resume = setup["resume"] or RunFiles(run_dir).latest.is_file()  # a restart after a failure resumes

    def leader(run_config, source, run_device, latest):
        trainer = new_or_resumed_trainer(run_config, source, run_device, latest, DataParallelTrainer)
        return trainer.join(channel)

    run = Run(config, run_dir, resume, trainer_factory=leader, device=device)
    if config.metrics.enabled:
        run.metrics_endpoint = metrics.start_endpoint(config.metrics.host, config.metrics.port, " (rank 0)")
    finished = threading.Event()
    watcher = threading.Thread(target=_watch_stop_requests, args=(setup["stop_request"], run, finished),
                               name="stop-requests", daemon=True)
    watcher.start()
    try:
        run.execute(resume)
    finally:
        finished.set()
        channel.send("stop")


def _follow(config: RunConfig, channel: CommandChannel, device: str) -> None:
    from learner.data import open_training_source

    source = open_training_source(config.env, Path(config.data.shards), config.run.seed, config.data,
                                  config.policy.action_chunk)
    try:
        trainer = DataParallelTrainer(config.trainer, config.policy, source, device, config.run.seed,
                                      fit_state=False).join(channel)
        trainer.follow()
    finally:
        source.close()


def train_worker(setup: dict[str, Any]) -> None:
    """The function every Ray Train worker runs."""
    import ray.train.torch

    config = from_dict(RunConfig, setup["config"])
    if config.run.torch_threads > 0:
        torch.set_num_threads(config.run.torch_threads)
    device = str(ray.train.torch.get_device())
    channel = CommandChannel()
    if channel.rank == 0:
        _lead(config, setup, channel, device)
    else:
        _follow(config, channel, device)


def _shared_paths(config: RunConfig) -> RunConfig:
    """The config with its data paths absolute, since workers need not start in the driver's directory."""
    data = dataclasses.replace(config.data, shards=str(Path(config.data.shards).resolve()),
                               demos=str(Path(config.data.demos).resolve()))
    return dataclasses.replace(config, data=data)


def use_gpus(config: RunConfig) -> bool:
    """run.device on the cluster: ``auto`` takes GPUs where the cluster has one for every worker."""
    import ray

    if config.run.device != "auto":
        return config.run.device == "cuda"
    return ray.cluster_resources().get("GPU", 0) >= config.data_parallel.workers


def train_data_parallel(config: RunConfig, run_dir: Path, resume: bool, created: bool) -> dict[str, Any]:
    """Run the training loop on a TorchTrainer worker group; returns the run's summary.

    The driver only waits: its first Ctrl-C / SIGTERM reaches rank 0, which stops after the round.
    A run directory this call created is removed if the run fails before its first checkpoint.
    """
    import ray
    from ray.train import FailureConfig, ScalingConfig
    from ray.train import RunConfig as TrainRunConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    section = config.data_parallel
    gpus = use_gpus(config)
    stop_request = ray.remote(num_cpus=0)(_StopRequest).remote()
    run_dir = run_dir.resolve()
    setup = {"config": dataclasses.asdict(_shared_paths(config)), "run_dir": str(run_dir), "resume": resume,
             "stop_request": stop_request}
    trainer = TorchTrainer(
        train_worker,
        train_loop_config=setup,
        scaling_config=ScalingConfig(num_workers=section.workers, use_gpu=gpus,
                                     resources_per_worker={"CPU": section.cpus_per_worker}),
        torch_config=TorchConfig(backend="nccl" if gpus else "gloo"),
        run_config=TrainRunConfig(name="data_parallel", storage_path=str(run_dir / "ray_train"),
                                  failure_config=FailureConfig(max_failures=section.max_failures),
                                  # Ray Train's print-to-logger patch would print every line twice.
                                  worker_runtime_env={"env_vars": {"RAY_TRAIN_ENABLE_PRINT_PATCH": "0"}}),
    )

    def forward_stop(signum: int, _frame) -> None:
        name = signal.Signals(signum).name
        print(f"[learner] {name}: rank 0 stops after this round (again to interrupt now)", flush=True)
        stop_request.request.remote(name)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    for stop_signal in (signal.SIGINT, signal.SIGTERM):
        signal.signal(stop_signal, forward_stop)
    print(f"[learner] data-parallel training on {section.workers} Ray Train workers "
          f"({'GPUs, NCCL' if gpus else 'CPUs, gloo'}); run directory: {run_dir}", flush=True)
    files = RunFiles(run_dir)
    try:
        _fit_in_background(trainer)
    except ray.train.TrainingFailedError as exc:
        if created and not files.latest.is_file():
            shutil.rmtree(run_dir, ignore_errors=True)
        raise RuntimeError(f"data-parallel training failed: {_first_line(exc)}") from exc
    return json.loads(files.summary.read_text())


def _fit_in_background(trainer) -> None:
    """``trainer.fit()`` off the main thread, where Ray Train installs no SIGINT handler of its own (it
    would abort the run at once); the main thread keeps the learner's stop-after-the-round handlers."""
    failure: list[BaseException] = []

    def fit() -> None:
        try:
            trainer.fit()
        except BaseException as exc:  # handed to the main thread, which raises it
            failure.append(exc)

    worker = threading.Thread(target=fit, name="ray-train-fit", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.5)
    if failure:
        raise failure[0]


def _first_line(error: Exception) -> str:
    lines = [line for line in str(error).splitlines() if line.strip()]
    return lines[-1] if lines else type(error).__name__
