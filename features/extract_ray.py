"""`vf extract --ray`: the same extraction with decoding and encoding on a Ray cluster.

Ray actors (`_Worker`), each holding the encoder once, take whole episodes: an actor decodes the
episode's videos (from the same dataset paths: a shared filesystem) and encodes them in the
extraction's batches, and returns the episode's frame columns and features. The driver (this
process) hands the episodes out in plan order through `ray.util.ActorPool` and takes the results
back in plan order, and `features.extract.extract` writes every row with its one `StoreWriter`
and journal, as a single process does. So:

- the store is the one a single process writes, row for row (the order is the plan's, not the
  order the actors finish in), and bit for bit wherever the actors compute as that process does
  (the same encoder and device kind, and the same torch thread count: `cpus_per_worker`);
- a killed actor is restarted by Ray and its episode retried (`max_restarts`,
  `max_task_retries`); a killed driver, or a cluster that lost its node, leaves the journal of
  the episodes written so far, and the same command run again resumes after them;
- the progress bar and the report are the driver's, over the whole store.

Ray tasks and actors rather than Ray Data: the unit of work is an episode whose frames are
decoded and encoded in one place (a video is read once, sequentially), the results are small
(samples x features) and must be written in plan order into a store with its own journal; Ray
Data's `map_batches` would add a dataset of rows to reorder and a second notion of progress, and
its LeRobot reader does not cover v2.x's one-file-per-episode video layout with stride sampling.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from features.encoders import ViewEncoder
from features.extract import (
    Encoded,
    Options,
    PlannedEpisode,
    _decode,
    encode_episode,
)
from features.views import ViewSet
from vfjax.formats.errors import VfError
from vfjax.formats.lerobot import EpisodeError, FrameTables, LocalDataset


class RayUnavailable(VfError):
    pass


class _Worker:
    """One actor: the encoder, built once, and the datasets' frame tables."""

    def __init__(
        self,
        make_encoder: Callable[[], ViewEncoder],
        datasets: list[LocalDataset],
        views: ViewSet,
        options: Options,
        threads: int,
    ):
        import torch

        torch.set_num_threads(threads)
        self.encoder = make_encoder()
        self.datasets, self.views, self.options = datasets, views, options
        self.tables = [FrameTables(ds) for ds in datasets]

    def pid(self) -> int:
        return os.getpid()

    def encode(self, p: PlannedEpisode):
        """The episode's Encoded, or its problem as plain values (an EpisodeError does not
        survive pickling: its constructor takes more than its message)."""
        problem = p.problem
        if problem is None:
            try:
                decoded = _decode(
                    self.datasets[p.dataset], self.tables[p.dataset], p, self.views, self.options
                )
            except EpisodeError as e:
                problem = e
            else:
                return encode_episode(self.encoder, decoded, self.options)
        return ("error", str(problem.root), problem.problem, problem.episode, problem.camera)


@dataclass(frozen=True)
class RayOptions:
    address: str | None = None  # None: a cluster of this machine, started here
    workers: int = 2  # actors
    cpus_per_worker: float = 1.0  # Ray's CPU resource per actor; also its torch threads
    gpus_per_worker: float = 0.0
    max_restarts: int = 3  # times Ray restarts a killed actor (its episode is retried)


def connect(options: RayOptions) -> dict:
    """ray.init (once per process); returns the cluster's resources."""
    try:
        import ray
    except ImportError:
        raise RayUnavailable(
            "ray is not installed (--ray needs the ray extra): pip install 'vfjax[torch,ray]'"
        ) from None
    if not ray.is_initialized():
        kwargs = {"address": options.address} if options.address else {"num_cpus": None}
        ray.init(
            **kwargs,
            include_dashboard=False,
            logging_level="warning",
            log_to_driver=False,
            # the workers import vfjax/features from this environment: same code, same versions
            runtime_env={"env_vars": {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}},
        )
    return ray.cluster_resources()


def ray_encoded(
    make_encoder: Callable[[], ViewEncoder], options: RayOptions
) -> Callable[..., Iterator[tuple[PlannedEpisode, Encoded | EpisodeError]]]:
    """The `encoded` argument of `features.extract.extract` that runs on a Ray cluster."""

    def encoded(
        todo: list[PlannedEpisode],
        datasets: list[LocalDataset],
        views: ViewSet,
        extract_options: Options,
    ) -> Iterator[tuple[PlannedEpisode, Encoded | EpisodeError]]:
        import ray
        from ray.util import ActorPool

        connect(options)
        remote = ray.remote(
            num_cpus=options.cpus_per_worker,
            num_gpus=options.gpus_per_worker,
            max_restarts=options.max_restarts,
            max_task_retries=options.max_restarts,
        )(_Worker)
        threads = max(1, int(options.cpus_per_worker))
        actors = [
            remote.remote(make_encoder, datasets, views, extract_options, threads)
            for _ in range(max(1, min(options.workers, len(todo))))
        ]
        try:
            pool = ActorPool(actors)
            results = pool.map(lambda a, p: a.encode.remote(p), todo)
            for p, result in zip(todo, results, strict=True):
                if isinstance(result, tuple):
                    _, root, problem, episode, camera = result
                    from pathlib import Path

                    result = EpisodeError(Path(root), problem, episode, camera)
                yield p, result
        finally:
            for a in actors:
                ray.kill(a)

    return encoded
