"""Rendering after a fork: async vector envs made after the parent rendered a camera observation.

Before the fix ``reset`` of such a vector env never returned (the forked workers waited
for llvmpipe threads that exist only in the parent). Each case runs in a fresh process
with a hard timeout, so a hang fails the test instead of blocking the suite.
"""

import os
import signal
import subprocess
import sys
import time

import pytest

#: The parent renders one depth observation, then makes and resets an async vector env.
_VEC_AFTER_RENDER = r"""
import sys, time
import gymnasium as gym
import uges_cli
from uges_cli.envs.renderers import display_facts

context = sys.argv[1]
env = gym.make("uges_cli:uges/Monolith-v0", obs="depth", image_size=16)
first, _ = env.reset(seed=0)
renderer, fork_safe = display_facts()
print("fork-safe:", fork_safe, "renderer:", renderer, flush=True)
kwargs = {} if context == "default" else {"vector_kwargs": {"context": context}}
t0 = time.perf_counter()
vec = gym.make_vec("uges_cli:uges/Monolith-v0", 2, vectorization_mode="async", obs="depth", image_size=16, **kwargs)
try:
    obs, _ = vec.reset(seed=0)
    obs, *_ = vec.step([2, 2])
    print("shape:", tuple(obs.shape), "same:", bool((vec.reset(seed=[0, 1])[0][0] == first).all()), flush=True)
except Exception as exc:
    print("error:", type(exc).__name__, exc, flush=True)
finally:
    print(f"seconds: {time.perf_counter() - t0:.2f}", flush=True)
    vec.close(terminate=True)
    env.close()
"""


def run(code, *args, env=None, timeout=60):
    """Run ``code`` in a fresh interpreter; its stdout and wall seconds.

    A hang fails the test at ``timeout``, and the child's whole process group is
    killed then: hung vector-env workers must not outlive the test.
    """
    child_env = {**os.environ, "MUJOCO_GL": "egl", **(env or {})}
    child_env = {k: v for k, v in child_env.items() if v is not None}  # None: unset it
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-c", code, *args], env=child_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise AssertionError(f"no answer within {timeout} s (a hang):\n{out}\n{err[-3000:]}") from None
    assert proc.returncode == 0, err[-3000:]
    return out, time.monotonic() - t0


def test_forked_workers_after_a_parent_render_return():
    # uges's own default (LP_NUM_THREADS unset): llvmpipe on the calling thread, safe to fork.
    out, seconds = run(_VEC_AFTER_RENDER, "default", env={"LP_NUM_THREADS": None})
    if "renderer: llvmpipe" in out:  # Mesa's software renderer (CI, headless servers): uges makes it fork-safe
        assert "fork-safe: True" in out, out
    if "fork-safe: True" in out:
        assert "shape: (2, 1, 16, 16) same: True" in out, out
    else:  # a driver uges cannot vouch for after a fork (a GPU's): refused at once, naming the fix
        assert "error: ForkedRendererError" in out and '"context": "spawn"' in out, out
    assert seconds < 30, out


def test_forked_workers_of_a_threaded_driver_fail_at_once_naming_spawn():
    # llvmpipe with its thread pool (as a user may have asked for): the workers would hang; they refuse.
    out, seconds = run(_VEC_AFTER_RENDER, "fork", env={"LP_NUM_THREADS": "2"})
    assert "fork-safe: False" in out, out
    assert "error: ForkedRendererError" in out and "forked after its parent had rendered" in out, out
    assert 'vector_kwargs={"context": "spawn"}' in out and "LP_NUM_THREADS=2" in out, out
    assert seconds < 30, out


def test_spawned_workers_render_whatever_the_driver():
    out, _ = run(_VEC_AFTER_RENDER, "spawn", env={"LP_NUM_THREADS": "2"})
    assert "shape: (2, 1, 16, 16) same: True" in out, out


_ENV_COPIED_BY_FORK = r"""
import os, sys
import gymnasium as gym
import numpy as np
import uges_cli
from uges_cli.envs.renderers import ForkedRendererError, display_facts

env = gym.make("uges/Monolith-v0", obs="rgbd", image_size=16, render_mode="rgb_array")
obs, _ = env.reset(seed=3)
frame = env.render()
print("fork-safe:", display_facts()[1], flush=True)
read, write = os.pipe()
pid = os.fork()
if pid == 0:  # the child steps and renders with the env it inherited: its own renderers, not the parent's
    os.close(read)
    try:
        again, _ = env.reset(seed=3)
        ok = np.array_equal(again, obs) and np.array_equal(env.render(), frame)
        env.step(2)
        env.close()
        os.write(write, b"child ok" if ok else b"child differs")
    except ForkedRendererError:
        os.write(write, b"child refused")
    os._exit(0)
os.close(write)
print(os.read(read, 100).decode(), flush=True)
os.waitpid(pid, 0)
after, _ = env.reset(seed=3)  # the parent's renderers are untouched by the child
print("parent ok" if np.array_equal(after, obs) and np.array_equal(env.render(), frame) else "parent differs")
env.close()
"""


@pytest.mark.parametrize("lp_threads", [None, "2"], ids=["uges-default", "thread-pool"])
def test_an_env_copied_by_a_fork_makes_its_own_renderers_or_refuses(lp_threads):
    # The child renders with renderers of its own, or refuses at once; the parent's are left alone.
    out, _ = run(_ENV_COPIED_BY_FORK, env={"LP_NUM_THREADS": lp_threads})
    if lp_threads is not None:
        assert "fork-safe: False" in out, out
    child = "child ok" if "fork-safe: True" in out else "child refused"
    assert child in out and "parent ok" in out, out
