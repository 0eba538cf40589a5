"""The private local Ray instance of ``uges run --executor ray`` without ``--address``: only what a run uses.

``ray.init()`` with no address starts, besides the GCS and the raylet, an
autoscaler monitor and a log monitor, and leaves the raylet's periodic work at
its cluster-sized rates. A private instance has a fixed size (``jobs x
threads`` CPUs, nothing to autoscale), sends no worker output to the driver
(``log_to_driver=False``) and has no dashboard to read metrics or task events,
so none of that is used. On a 2-core machine it is not free: measured with two
idle actors, the two monitors took 1.0-1.5 s of CPU while the instance started
(it started in 3.0-3.5 s without them, 4.1-5.3 s with) and about 1 s a minute
after; the slower raylet timers below took the raylet's idle CPU from 0.8-1.0
to 0.5 s a minute. That CPU is taken from the cells and from the first
dataset, which every cell waits for.

So the instance is started the way ``ray.init()`` starts one
(``ray._private.node.Node``, head, with a reaper process that ends it if this
process dies), minus those two processes, and this process connects to it. The
node class is not Ray's public API: where it cannot be used (another Ray
version), the instance is started by ``ray.init()`` with the same settings.
"""

from __future__ import annotations

import logging
from typing import Any

#: Bytes of object store (Ray's minimum is 75 MiB): the tasks exchange only small messages.
OBJECT_STORE_BYTES = 128 * 1024**2

#: Ray settings for a private instance (Ray's ``_system_config``). Nothing reads metrics or task
#: events without a dashboard (collecting them took about 3% of a core, idle, with two actors). The
#: raylet's timers are for a cluster's scheduling, object transfers and disk and memory watch; on
#: one node of a few CPUs, once a second is enough. The memory monitor is off (the kernel's OOM
#: killer still ends a worker that runs the machine out of memory, as with ``--jobs``; its task
#: then fails with the signal named, and resumes on a rerun).
SYSTEM_CONFIG = {
    "enable_metrics_collection": False,
    "task_events_report_interval_ms": 0,
    "io_context_event_loop_lag_collection_interval_ms": -1,
    "memory_monitor_refresh_ms": 0,
    "raylet_report_resources_period_milliseconds": 1000,
    "raylet_check_gc_period_milliseconds": 1000,
    "kill_idle_workers_interval_ms": 1000,
    "object_manager_timer_freq_ms": 1000,
    "local_fs_monitor_interval_ms": 1000,
}

#: How this process connects to Ray: quiet (no dashboard, no worker output, warnings only).
QUIET = {"log_to_driver": False, "logging_level": logging.WARNING}


class LocalInstance:
    """A private Ray instance of ``num_cpus`` CPUs, connected on :meth:`start`, ended on :meth:`stop`."""

    def __init__(self, ray: Any, num_cpus: int):
        self.ray = ray
        self.num_cpus = num_cpus
        self.node: Any = None  # Ray's node object, when this process started the processes itself

    def start(self) -> None:
        """Start the instance and connect this process to it (Ray's own exception when it cannot)."""
        node = self._start_node()
        if node is None:
            self.ray.init(num_cpus=self.num_cpus, object_store_memory=OBJECT_STORE_BYTES,
                          include_dashboard=False, _system_config=SYSTEM_CONFIG, **QUIET)
            return
        try:
            self.ray.init(address=node.address, **QUIET)
        except BaseException:
            node.kill_all_processes(check_alive=False, allow_graceful=False)
            raise
        self.node = node

    def stop(self) -> None:
        """Disconnect and end the instance's processes (``ray.shutdown`` does both when ``ray.init`` started them)."""
        self.ray.shutdown()
        if self.node is not None:
            self.node.kill_all_processes(check_alive=False, allow_graceful=True)
            self.node = None

    def _start_node(self) -> Any:
        """The head node's processes without the two monitors, or None where this Ray has no such node class."""
        try:
            from ray._private.node import Node
            from ray._private.parameter import RayParams

            params = RayParams(num_cpus=self.num_cpus, object_store_memory=OBJECT_STORE_BYTES,
                               include_dashboard=False, include_log_monitor=False, no_monitor=True,
                               _system_config=dict(SYSTEM_CONFIG))
        except (ImportError, TypeError, AttributeError):
            return None
        # As ray.init() does: the reaper ends the processes if this one dies without stop().
        return Node(params, head=True, shutdown_at_exit=False, spawn_reaper=True, ray_init_cluster=True)


__all__ = ["LocalInstance", "OBJECT_STORE_BYTES", "SYSTEM_CONFIG"]
