"""Starting the ray executor's local instance: a start that times out under load is tried again, a cluster is not."""

import pytest

from uges_cli.errors import UgesError
from uges_cli.run.executors import ray_tasks


class FlakyRay:
    """Stands in for the ``ray`` module: ``ray.init`` fails its first ``fails`` calls, as a start under load can."""

    def __init__(self, fails: int):
        self.fails, self.inits, self.shutdowns, self.up = fails, 0, 0, False

    def is_initialized(self):
        return self.up

    def init(self, **kwargs):
        self.inits += 1
        if self.inits <= self.fails:
            raise RuntimeError("Timed out waiting for file /tmp/ray/session_x/gcs_server_port_y")
        self.up = True

    def shutdown(self):
        self.shutdowns += 1
        self.up = False

    def cluster_resources(self):
        return {"CPU": 2.0}


@pytest.mark.parametrize("fails", [0, 1, ray_tasks.LOCAL_STARTS - 1])
def test_a_local_start_that_times_out_is_tried_again(monkeypatch, fails):
    fake = FlakyRay(fails)
    monkeypatch.setattr(ray_tasks, "import_ray", lambda: fake)
    with ray_tasks.RayExecutor(2, 1) as ex:
        assert ex.cpus == 2 and fake.up
    assert fake.inits == fails + 1 and not fake.up  # the command's own instance is shut down at the end


def test_a_local_start_that_keeps_failing_says_why_in_one_line(monkeypatch):
    fake = FlakyRay(ray_tasks.LOCAL_STARTS)
    monkeypatch.setattr(ray_tasks, "import_ray", lambda: fake)
    with pytest.raises(UgesError, match=r"could not start or reach a local Ray instance \(RuntimeError: Timed out"):
        ray_tasks.RayExecutor(2, 1).__enter__()
    assert fake.inits == ray_tasks.LOCAL_STARTS and not fake.up


def test_a_cluster_that_does_not_answer_is_not_tried_again(monkeypatch):
    fake = FlakyRay(1)
    monkeypatch.setattr(ray_tasks, "import_ray", lambda: fake)
    with pytest.raises(UgesError, match="the Ray cluster at 10.0.0.1:6379"):
        ray_tasks.RayExecutor(2, 1, address="10.0.0.1:6379").__enter__()
    assert fake.inits == 1
