"""Where the chunks run: the `Backend` protocol, `LocalBackend` (this process, one chunk per
device) and `RayBackend` (actors on a Ray cluster).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import sys
import warnings
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from tvsjax._errors import UserError
from tvsjax.sweep.runner import ChunkRunner
from tvsjax.sweep.spec import SweepSpec, parse_spec, plain_document

# --- backends ------------------------------------------------------------------------------------

ChunkJob = tuple[int, np.ndarray]  # (chunk id, values (m, d))


class Backend(Protocol):
    """Where a sweep's chunks run. `run_sweep` calls, in order: `connect()` (fail fast on a bad
    address or a missing engine, before any simulation), `start(spec)` (build and compile the
    chunk function; sets `compile_s`), `map(jobs)` (yield `(chunk id, kpis (m, k), status (m,))`
    for every `(chunk id, values (m, d))` job, in any order), `close()`; `describe()` goes into
    the summary. `name` labels the progress bar."""

    name: str
    compile_s: float | None

    def connect(self) -> None: ...

    def describe(self) -> dict[str, Any]: ...

    def start(self, spec: SweepSpec) -> None: ...

    def map(self, jobs: Sequence[ChunkJob]) -> Iterator[tuple[int, np.ndarray, np.ndarray]]: ...

    def close(self) -> None: ...


class LocalBackend:
    """Run the chunks in this process, sharded over `devices` (default: every device of JAX's
    default backend; one device = no sharding). `runner`: reuse an existing `ChunkRunner`."""

    name = "local"

    def __init__(self, devices: Sequence[Any] | None = None, runner: ChunkRunner | None = None):
        self.devices = devices
        self.runner = runner
        self.compile_s: float | None = None

    def connect(self) -> None:
        """Nothing to connect to: the local backend runs in this process."""

    def describe(self) -> dict[str, Any]:
        import jax

        devs = self.devices if self.devices is not None else jax.devices()
        return {
            "backend": "local",
            "devices": [str(d) for d in devs],
            "jax_backend": jax.default_backend(),
        }

    def start(self, spec: SweepSpec) -> None:
        import jax

        if self.runner is None:
            devs = self.devices if self.devices is not None else jax.devices()
            self.runner = ChunkRunner.from_spec(spec, devices=devs if len(devs) > 1 else None)
        self.compile_s = self.runner.compile()

    def map(self, jobs: Sequence[ChunkJob]) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        jobs = list(jobs)
        step = self.runner.n_devices
        for g in range(0, len(jobs), step):
            group = jobs[g : g + step]
            results = self.runner.run_group([v for _, v in group])
            for (cid, _), (kp, st) in zip(group, results, strict=True):
                yield cid, kp, st

    def close(self) -> None:
        """Nothing to release (the compiled runner is kept for reuse)."""


def default_cache_dir() -> str:
    """Persistent JAX compilation cache of the Ray actors: $TVSJAX_JAX_CACHE, else
    ~/.cache/tvsjax/jax (on each node)."""
    return os.environ.get("TVSJAX_JAX_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "tvsjax", "jax"
    )


def check_ray_address(address: str, timeout: float = 3.0) -> None:
    """Fail fast (UserError) if a "host:port" or "ray://host:port" address does not accept a
    TCP connection; "auto" and "local" are left to `ray.init`."""
    if address in ("auto", "local"):
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise UserError(
            f"Ray address {address!r}: expected HOST:PORT (the head's GCS address, e.g. "
            "10.0.0.1:6379), ray://HOST:10001 (Ray client) or 'auto'"
        )
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise UserError(
            f"Ray address {address}: cannot reach the Ray head ({exc}); start it with "
            "'ray start --head' there, check the address and port, or use the local backend"
        ) from None


class RayBackend:
    """Run the chunks on Ray actors (optional extra: pip install 'tvsjax[ray]').

    `address`: an existing cluster ("HOST:PORT", "ray://HOST:10001", "auto"); None starts a
    local Ray instance with `workers * num_cpus` CPUs unless Ray is already initialised in
    this process. Each of the `workers` actors reserves `num_cpus` CPUs and `num_gpus` GPUs,
    builds the base scenario from the spec document, enables a persistent JAX compilation
    cache at `cache_dir` (in the actor's own process) and compiles the chunk function once;
    chunks are actor tasks that Ray retries (`max_task_retries`) on a restarted actor
    (`max_restarts`) when a worker dies.
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        workers: int = 2,
        num_cpus: float = 1,
        num_gpus: float = 0,
        cache_dir: str | None = None,
        max_retries: int = 3,
        runtime_env: Mapping[str, Any] | None = None,
    ):
        if workers < 1:
            raise UserError(f"RayBackend: workers must be >= 1, got {workers}")
        if num_cpus <= 0 or num_gpus < 0:
            raise UserError(
                f"RayBackend: num_cpus must be > 0 and num_gpus >= 0, got {num_cpus}, {num_gpus}"
            )
        self.address = address
        self.workers = workers
        self.num_cpus = num_cpus
        self.num_gpus = num_gpus
        self.cache_dir = cache_dir
        self.max_retries = max_retries
        self.runtime_env = dict(runtime_env) if runtime_env else None
        self.compile_s: float | None = None
        self._actors: list[Any] = []
        self._started_ray = False
        self._ray = None
        self._resources: dict[str, float] = {}

    def connect(self) -> None:
        """Import Ray and connect (or start a local instance); UserError when that fails."""
        try:
            import ray
        except ImportError:
            raise UserError(
                "the Ray backend needs Ray: pip install 'tvsjax[ray]' (or use the local backend)"
            ) from None
        self._ray = ray
        if self.address is not None:
            check_ray_address(self.address)
        if not ray.is_initialized():
            self._init()
        res = ray.cluster_resources()
        self._resources = {k: v for k, v in res.items() if k in ("CPU", "GPU")}
        need = {"CPU": self.workers * self.num_cpus, "GPU": self.workers * self.num_gpus}
        for k, v in need.items():
            if v > self._resources.get(k, 0.0):  # an autoscaler may still add nodes: no error
                print(
                    f"tvsjax sweep: warning: {self.workers} Ray workers need {v:g} {k} in all, "
                    f"the cluster has {self._resources.get(k, 0.0):g} now; actors wait until "
                    "the resources appear",
                    file=sys.stderr,
                )

    def _init(self) -> None:
        ray = self._ray
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if self.runtime_env:
            kw["runtime_env"] = self.runtime_env
        try:
            with warnings.catch_warnings():
                # ray.init starts its daemons with fork+exec; JAX warns about any fork, but
                # nothing of JAX runs in the child before the exec.
                warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
                if self.address is None:
                    ray.init(num_cpus=math.ceil(self.workers * self.num_cpus), **kw)
                else:
                    ray.init(address=self.address, **kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise UserError(f"Ray address {self.address}: cannot connect to Ray: {exc}") from None
        self._started_ray = True

    def describe(self) -> dict[str, Any]:
        res = self._resources
        return {
            "backend": "ray",
            "address": self.address,
            "workers": self.workers,
            "num_cpus_per_worker": self.num_cpus,
            "num_gpus_per_worker": self.num_gpus,
            "cluster_resources": {k: v for k, v in res.items() if k in ("CPU", "GPU")},
            "cache_dir": self.cache_dir or default_cache_dir(),
        }

    def start(self, spec: SweepSpec) -> None:
        ray = self._ray
        actor_cls = ray.remote(_SweepWorker).options(
            num_cpus=self.num_cpus,
            num_gpus=self.num_gpus,
            max_restarts=self.max_retries,
            max_task_retries=self.max_retries,
        )
        doc = plain_document(spec.document)
        self._actors = [
            actor_cls.remote(doc, spec.source, self.cache_dir) for _ in range(self.workers)
        ]
        times = ray.get([a.compile.remote() for a in self._actors])
        self.compile_s = max(times)

    def map(self, jobs: Sequence[ChunkJob]) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        from ray.util import ActorPool

        pool = ActorPool(self._actors)
        yield from pool.map_unordered(lambda a, job: a.run_chunk.remote(*job), list(jobs))

    def close(self) -> None:
        ray = self._ray
        for a in self._actors:
            with contextlib.suppress(Exception):
                ray.kill(a)
        self._actors = []
        if self._started_ray:
            ray.shutdown()
            self._started_ray = False


class _SweepWorker:
    """A Ray actor body (wrapped by `ray.remote` in `RayBackend.start`)."""

    def __init__(self, doc: Mapping[str, Any], source: str, cache_dir: str | None):
        import jax

        # The actor owns its process: enabling the persistent cache here changes no user state.
        cache = cache_dir or default_cache_dir()
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        spec = parse_spec(doc, source)
        self.runner = ChunkRunner.from_spec(spec)

    def compile(self) -> float:
        return self.runner.compile()

    def run_chunk(self, cid: int, values: np.ndarray):
        kp, st = self.runner.run(values)
        return cid, kp, st
