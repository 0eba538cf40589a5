"""The MuJoCo renderers of the envs and the teleop window, and when a forked process may use them.

MuJoCo's EGL backend opens one display per process (``mujoco.egl.EGL_DISPLAY``), the
first time a renderer is made. A process forked after that inherits the display but
not the driver's threads: Mesa's llvmpipe rasterises on a pool of worker threads made
with the display, so a forked child's first frame waits forever for threads that do
not exist in it. That is ``gymnasium.make_vec(..., vectorization_mode="async")`` after
one camera observation in the parent: Python forks the workers by default on Linux,
and ``reset`` never returned. Two rules keep it from hanging:

* llvmpipe rasterises on the calling thread: :mod:`uges_cli.envs` sets
  ``LP_NUM_THREADS=0`` unless the user set it. No worker threads, nothing for a fork to
  lose, and the small frames of these envs render faster than with the pool (48-pixel
  rgbd steps 0.8 ms against 1.3 ms on 2 cores);
* a forked process whose parent opened a display uges cannot vouch for (another driver,
  such as NVIDIA's, llvmpipe with worker threads, a display opened by someone else, or
  another GL backend) refuses to render, at once, with :class:`ForkedRendererError`,
  which names the fix: start the workers with ``"spawn"``.

A renderer is bound to the process that made it; :func:`made_here` tells an owner
whether the one it holds was inherited, so it makes its own instead.
"""

from __future__ import annotations

import os
import sys

import mujoco

from uges_cli.errors import UgesError

__all__ = ["ForkedRendererError", "SPAWN_HINT", "display_facts", "keep_inherited", "made_here", "make_renderer"]

#: The call that starts vector-env workers without inheriting any GL state.
SPAWN_HINT = ('gymnasium.make_vec(..., vectorization_mode="async", vector_kwargs={"context": "spawn"}), '
              'or multiprocessing.get_context("spawn") for your own workers')


class ForkedRendererError(UgesError, RuntimeError):
    """This process was forked from one whose GL state it cannot render with."""


# What this process knows of the GL state it renders with (module globals: a fork copies them).
_state: dict = {
    "display": None,  # the EGL display a uges renderer opened in this process or an ancestor
    "fork_safe": False,  # whether that display renders in a forked child (single-threaded llvmpipe)
    "renderer": "",  # GL_RENDERER of that display, for the error message
    "rendered_in": None,  # pid of the last process that made a uges renderer
    "inherited": None,  # in a forked child: why its GL state cannot render (None: it can, or none inherited)
}


def _egl_display():
    egl = sys.modules.get("mujoco.egl")
    return None if egl is None else getattr(egl, "EGL_DISPLAY", None)


def _gl_renderer() -> str:
    """The current context's GL_RENDERER (``llvmpipe (LLVM 15.0.7, 256 bits)``), or '' if it cannot be read."""
    try:
        from OpenGL import GL

        name = GL.glGetString(GL.GL_RENDERER)
    except Exception:  # no PyOpenGL, no current context: unknown, so never vouched for
        return ""
    return name.decode(errors="replace") if isinstance(name, bytes) else str(name or "")


def _single_threaded(renderer: str) -> bool:
    # softpipe never has worker threads; llvmpipe has none at LP_NUM_THREADS=0.
    name = renderer.lower()
    return name.startswith("softpipe") or (name.startswith("llvmpipe")
                                           and os.environ.get("LP_NUM_THREADS", "").strip() == "0")


def _after_fork_in_child() -> None:
    display = _egl_display()
    if display is not None:
        if display is _state["display"] and _state["fork_safe"]:
            return
        driver = f"GL renderer {_state['renderer']!r}" if display is _state["display"] and _state["renderer"] \
            else "a GL driver uges cannot vouch for after a fork"
        _state["inherited"] = f"MUJOCO_GL=egl, {driver}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'unset')}"
    elif _state["rendered_in"] is not None:
        _state["inherited"] = f"MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}"


if hasattr(os, "register_at_fork"):  # POSIX; elsewhere processes are spawned, never forked
    os.register_at_fork(after_in_child=_after_fork_in_child)


def display_facts() -> tuple[str, bool]:
    """The GL renderer of the EGL display a uges renderer opened (here or in an ancestor), and whether
    a forked child may render with it; ``("", False)`` before one was opened."""
    return _state["renderer"], bool(_state["fork_safe"])


def made_here(pid: int | None) -> bool:
    """Whether a renderer made in process ``pid`` belongs to this process (not one inherited by a fork)."""
    return pid == os.getpid()


#: Renderers a fork copied from the parent, held so that they are never freed here.
_inherited: list[mujoco.Renderer] = []


def keep_inherited(renderer: mujoco.Renderer) -> None:
    """Hold an inherited renderer for the life of this process, unused.

    Dropping it would free it (``mujoco.Renderer.__del__``), through GL state this
    process does not own: the very call that can hang.
    """
    _inherited.append(renderer)


def make_renderer(model: mujoco.MjModel, size: int) -> mujoco.Renderer:
    """A square offscreen renderer of ``size`` pixels, without shadows or reflections.

    Raises:
        ForkedRendererError: this process was forked after its parent rendered with GL
            state a child cannot use (see the module docstring); raised before any GL
            call, so it comes at once instead of a hang.
    """
    if _state["inherited"] is not None:
        raise ForkedRendererError(
            f"this process was forked after its parent had rendered with MuJoCo ({_state['inherited']}), and a "
            f"forked process cannot render with the GL state it inherits (it would hang); start the workers "
            f"with spawn: {SPAWN_HINT}")
    opening = _egl_display() is None
    renderer = mujoco.Renderer(model, height=size, width=size)
    display = _egl_display()
    if opening and display is not None:  # this call opened the display: its context is current now
        _state.update(display=display, renderer=_gl_renderer())
        _state["fork_safe"] = _single_threaded(_state["renderer"])
    _state["rendered_in"] = os.getpid()
    # Belt and braces with the XML (shadowsize=0, reflectance=0): shadow and
    # reflection passes are what make llvmpipe frames ~10x slower.
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    return renderer
