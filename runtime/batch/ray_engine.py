"""The Ray engine: one dataset row per input, `map_batches` over an actor pool that loads the models once.

Needs the optional extra `sharp-edge[cluster]` (`ray[data]`); it is imported only when this engine runs.
Without an address it starts a private local instance on the CPUs this process may use; with
`--address` it joins that cluster. Each actor reserves `num_cpus` = its intra-op threads, so Ray never
places more threads on a node than it has CPUs. Actors run exactly the local engine's per-input code
(`runtime.batch.job.InputRunner`) and write straight into `--out`: on a cluster the models folder,
the inputs and `--out` must be on storage every node sees, at the same paths (the driver checks them
before it submits anything; a node that cannot read them fails its inputs with that error). The status
rows come back through Ray and the report is built from them on the driver.
"""

from __future__ import annotations

import json
import logging
import warnings

from runtime.batch.engines import EngineRequest

LOCAL_OBJECT_STORE_BYTES = 256 * 1024 * 1024  # rows are a few hundred bytes: a small store suffices


def missing_reason() -> str | None:
    """Why the Ray engine cannot run here, or None when `ray.data` imports."""
    try:
        import ray.data  # noqa: F401
    except ImportError as e:
        return f"the Ray engine needs ray[data] (pip install 'sharp-edge[cluster]'): {e}"
    return None


class RayInputWorker:
    """A Ray Data callable class: the models once per actor, then one status row per input row."""

    def __init__(self, config: dict) -> None:
        from runtime.batch.job import InputRunner
        from runtime.cli import quiet_native_logs

        quiet_native_logs()
        self.runner = InputRunner(config)

    def __call__(self, batch: dict) -> dict:
        rows = [self.runner.run(json.loads(str(job))) for job in batch["job"]]
        return {"row": [json.dumps(r) for r in rows]}


def _pool_args(size: int) -> dict:
    from ray.data import ActorPoolStrategy

    try:
        return {"compute": ActorPoolStrategy(size=size)}
    except TypeError:  # older Ray: the pool size is `concurrency`
        return {"concurrency": size}


def run(request: EngineRequest) -> dict:
    reason = missing_reason()
    if reason is not None:
        from runtime.cli_errors import UsageError

        raise UsageError(reason)
    with warnings.catch_warnings():  # Ray's own deprecation notices about its internal settings
        warnings.simplefilter("ignore", DeprecationWarning)
        return _run(request)


def _run(request: EngineRequest) -> dict:
    import ray
    import ray.data

    from runtime.core.cpu import available_cpus
    from runtime.interrupt import Interrupted

    if request.address:
        ray.init(address=request.address, log_to_driver=False, logging_level=logging.ERROR)
    else:  # "local": a private instance even where RAY_ADDRESS points at a cluster
        ray.init(address="local", num_cpus=available_cpus(), include_dashboard=False, log_to_driver=False,
                 logging_level=logging.ERROR, object_store_memory=LOCAL_OBJECT_STORE_BYTES)
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        size = max(1, min(request.workers or cpus // request.threads, len(request.jobs) or 1))
        info = {"engine": "ray", "workers": size, "threads_per_worker": request.threads, "cpus": cpus,
                "address": request.address or "local instance", "ray": ray.__version__,
                "nodes": sum(1 for n in ray.nodes() if n.get("Alive"))}
        if not request.jobs:
            return info
        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = False
        context.enable_auto_log_stats = False
        logging.getLogger("ray.data").setLevel(logging.ERROR)
        dataset = ray.data.from_items([{"job": json.dumps(j)} for j in request.jobs],
                                      override_num_blocks=len(request.jobs))
        rows = dataset.map_batches(RayInputWorker, fn_constructor_kwargs={"config": request.worker}, batch_size=1,
                                   num_cpus=request.threads, batch_format="numpy", **_pool_args(size))
        seen: set[int] = set()
        try:
            for item in rows.iter_rows():
                row = json.loads(str(item["row"]))
                seen.add(row["index"])
                request.on_row(row)
        except Interrupted:
            raise
        except Exception as e:  # noqa: BLE001 (Ray gave up on some rows, e.g. actors lost: they fail, the report stays)
            from runtime.batch.job import base_row

            reason = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
            for job in request.jobs:
                if job["index"] not in seen:
                    request.on_row({**base_row(job), "error": f"the Ray job failed: {reason}", "worker": None})
        return info
    finally:
        ray.shutdown()
