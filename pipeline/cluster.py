"""Past one machine: Phase 1's shards and the benchmark grid's runs as Ray tasks (`--ray [ADDRESS]`).

Ray (the engine under RLlib and Ray Tune) schedules one task per shard, each on one CPU, on a
local instance started for the command or on a running cluster (`ray start --head`). A worker on
another machine cannot write to the driver's disk, so each task writes its shard in a temporary
folder of its own and returns the file's bytes through Ray; the driver checks them against the
shard's manifest entry and writes them under the same temporary-name-then-rename as a local
collection. The source (and actor) checkpoints travel the other way, once, as bytes in Ray's
object store. The shards are the bytes a local pool writes: the same episodes, seeds and labels.

A task that fails (its worker killed, its node lost) is not retried: the collection stops with a
DatasetError naming the shard, keeps the shards already written, and `--resume` collects the rest.

The grid (`dronekt benchmark run --ray`) runs each (method, task, seed) as a task of its own, once
what it needs has finished (pipeline.benchmark.dependencies). Its run folders are far larger than
a shard (datasets, checkpoints), so, as Ray Tune's storage_path, `--runs` must be storage that every
node mounts at the same path; a task checks this before it starts. A run that fails is retried once
(a PPO run goes on from its checkpoint), then reported with the runs that needed it. Results
come back through Ray: the driver writes the result files.
"""

from __future__ import annotations

import os
import secrets
import socket
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from dronekt.pipeline.errors import ConfigError, DatasetError, GridError
from dronekt.pipeline.runinfo import sha256, write_json

LOCAL = "local"  # `--ray` without an address: a Ray instance on this machine, for this command only


def connect(address: str) -> None:
    """Start a local Ray instance (`local`) or join the cluster at `address` (`auto`, HOST:PORT)."""
    import ray

    if ray.is_initialized():
        return
    try:
        ray.init(address=None if address == LOCAL else address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    except ConnectionError as err:
        raise ConfigError(f"--ray {address}: no Ray cluster there ({err}); start one with `ray start --head` "
                         "or give --ray alone for a local instance") from None


def _collect_shard_task(fly: Callable, init: Callable, job, source: bytes, actor: bytes | None
                        ) -> tuple[dict, list[dict], bytes]:
    """One shard on a Ray worker (`fly(job)`, after `init()`: collect's), in a folder of its own, from the
    agents' bytes; its entry, episodes and file bytes."""
    init()
    with tempfile.TemporaryDirectory(prefix="dronekt-ray-") as tmp:
        source_zip = Path(tmp, "source.zip")
        source_zip.write_bytes(source)
        actor_zip = None
        if actor is not None:
            actor_zip = Path(tmp, "actor.zip")
            actor_zip.write_bytes(actor)
        entry, episodes = fly(replace(job, root=tmp, source_zip=str(source_zip),
                                      actor_zip=actor_zip and str(actor_zip)))
        return entry, episodes, Path(tmp, job.shard).read_bytes()


def failure(err: Exception) -> str:
    """A failed Ray task's reason in one line: its own exception's type and last line (a RayTaskError
    wraps the task's exception, whose traceback ends with that line)."""
    cause = getattr(err, "cause", None) or err
    last = (str(cause).strip().splitlines() or [""])[-1]
    return f"{type(cause).__name__}: {last[:300]}" if last else type(cause).__name__


def write_shard(root: Path, entry: dict[str, Any], data: bytes) -> None:
    """A shard's bytes from a worker, written as the local writer does: under `<name>.tmp`, synced,
    checked against its entry, then renamed, so that no half file ever has a final name."""
    path = root / entry["file"]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    if tmp.stat().st_size != entry["bytes"] or sha256(tmp) != entry["sha256"]:
        tmp.unlink()
        raise DatasetError(f"{path}: the bytes that came back through Ray are not the shard its worker wrote "
                           f"({entry['bytes']} bytes, sha256 {entry['sha256'][:12]}...)")
    os.replace(tmp, path)


def collect_shards(address: str, root: Path, jobs: list, workers: int, fly: Callable, init: Callable
                   ) -> Iterator[tuple[dict, list[dict]]]:
    """Each of collect's shard jobs as a Ray task (`fly`, after `init`: collect hands them over), at most
    `workers` at a time; yields (entry, episodes) as shards finish, each already written under its final name."""
    import ray

    connect(address)
    task = ray.remote(num_cpus=1, max_retries=0)(_collect_shard_task)
    blobs: dict[str, Any] = {}

    def blob(path: str | None):
        if path is not None and path not in blobs:
            blobs[path] = ray.put(Path(path).read_bytes())
        return None if path is None else blobs[path]

    pending, running = list(jobs), {}
    while pending or running:
        while pending and len(running) < workers:
            job = pending.pop(0)
            running[task.remote(fly, init, job, blob(job.source_zip), blob(job.actor_zip))] = job
        (done,), _ = ray.wait(list(running), num_returns=1)
        job = running.pop(done)
        try:
            entry, episodes, data = ray.get(done)
        except ray.exceptions.RayError as err:
            for ref in running:
                ray.cancel(ref, force=True)
            raise DatasetError(f"{root / job.shard}: its Ray task failed ({failure(err)}); "
                               "the shards written so far are kept, `dronekt collect --resume` collects the "
                               "rest") from None
        write_shard(root, entry, data)
        yield entry, episodes


GRID_TOKEN = ".ray-grid"  # written in --runs by the driver, read by every task: is it the same storage?


@dataclass(frozen=True)
class Grid:
    """What the cluster needs of a grid, handed over by it (the grid imports the cluster, not the other
    way): how to run a job, name it and its outcome, and where its result file goes."""

    run_job: Callable[..., dict | None]
    describe: Callable[[tuple], str]
    outcome: Callable[[dict | None], str]
    result_path: Callable[[Path, str, str, int], Path]


def _grid_task(run_job: Callable, cwd: str, token: str, job: tuple, settings: dict) -> dict | None:
    """One run of the grid on a Ray worker, in the driver's working directory where this node has
    it (so that relative paths, and those the run folders record, are the driver's); its result
    comes back to the driver, which writes the result file."""

    here, runs = os.getcwd(), Path(settings["runs"])
    if os.path.isdir(cwd):
        os.chdir(cwd)
    elif not runs.is_absolute():
        raise GridError(f"{cwd}: the driver's working directory is not on node {socket.gethostname()}; give "
                         "--runs as an absolute path on storage every node mounts")
    try:
        marker = runs / GRID_TOKEN
        if not marker.is_file() or marker.read_text() != token:
            raise GridError(f"{runs.resolve()}: not the driver's --runs folder on node {socket.gethostname()}; "
                             "on a cluster --runs must be storage every node mounts")
        with tempfile.TemporaryDirectory(prefix="dronekt-results-") as results:
            return run_job(job, **{**settings, "results": Path(results)})
    finally:
        os.chdir(here)


def run_jobs(address: str, grid: Grid, graph: dict[tuple, tuple[tuple, ...]], settings: dict[str, Any],
             cpus: dict[tuple, int], log, retries: int = 1) -> list[dict]:
    """Each job of `graph` ({job: the jobs it needs}) as a Ray task with cpus[job] CPUs (at most a
    node's), started once what it needs has finished; a failed job is retried `retries` times, then
    it and the jobs that need it are reported in a GridError, after every other job has run."""
    import ray

    describe, outcome, result_path = grid.describe, grid.outcome, grid.result_path

    connect(address)
    node_cpus = max(int(node["Resources"].get("CPU", 1)) for node in ray.nodes() if node["Alive"])
    runs = Path(settings["runs"])
    runs.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(8)
    (runs / GRID_TOKEN).write_text(token)
    task = ray.remote(max_retries=0)(_grid_task)
    pending, running, finished, failed, tries = dict(graph), {}, set(), {}, dict.fromkeys(graph, 0)
    done = []
    while pending or running:
        for job, needs in list(pending.items()):  # in graph order: what a job needs comes before it
            lost = [n for n in needs if n in failed]
            if lost:
                failed[job] = f"not run: it needs {describe(lost[0])}"
                log(f"skip {describe(job)}: {failed[job]}")
                del pending[job]
            elif all(n in finished for n in needs):
                log(f"run  {describe(job)}" + (f" (try {tries[job] + 1})" if tries[job] else ""))
                ref = task.options(num_cpus=min(cpus[job], node_cpus)).remote(grid.run_job, os.getcwd(), token, job,
                                                                              settings)
                running[ref] = job
                del pending[job]
        if not running:
            break
        (ref,), _ = ray.wait(list(running), num_returns=1)
        job = running.pop(ref)
        try:
            result = ray.get(ref)
        except ray.exceptions.RayError as err:
            tries[job] += 1
            if tries[job] <= retries:
                log(f"retry {describe(job)}: {failure(err)}")
                pending[job] = graph[job]
            else:
                failed[job] = failure(err)
                log(f"failed {describe(job)} after {tries[job]} tries: {failed[job]}")
            continue
        finished.add(job)
        log(f"done {describe(job)}: {outcome(result)}")
        if result is not None:
            write_json(result_path(Path(settings["results"]), result["method"], result["task"], result["seed"]),
                       result)
            done.append(result)
    if failed:
        raise GridError(f"{len(failed)} run(s) of the grid did not finish: "
                        + "; ".join(f"{describe(job)}: {why}" for job, why in failed.items())
                        + f". The {len(finished)} finished ones kept their result files; the same command "
                          "runs the rest again")
    return done
