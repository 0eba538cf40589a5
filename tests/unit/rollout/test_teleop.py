"""The teleop recorder, headless: SDL's dummy video driver and injected key events.

The "operator" is the scripted expert: each time the recorder waits for input,
the event source reads the robot's pose and presses the key of the expert's action,
or a discard / re-record / quit key where a test asks for one.
"""

import gymnasium as gym
import numpy as np
import pygame
import pytest

from uges_cli.envs.monolith import BACKWARD, FORWARD, LEFT, RIGHT
from uges_cli.envs.monolith_expert import expert_action
from uges_cli.errors import UgesError
from uges_cli.rollout import teleop
from uges_cli.rollout.core import episode_seed

ACTION_KEYS = {LEFT: pygame.K_LEFT, RIGHT: pygame.K_RIGHT, FORWARD: pygame.K_UP, BACKWARD: pygame.K_DOWN}


@pytest.fixture(autouse=True)
def headless(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")


class ExpertOperator:
    """An event source: the expert's key each step; ``plan[(attempt, step)]`` overrides it with a key.

    When the recorder holds the final result, Enter closes the window (``holds`` counts those calls).
    """

    def __init__(self, plan=None, drive=None):
        self.plan = dict(plan or {})
        self.drive = drive  # a fixed action instead of the expert's
        self.calls = 0
        self.holds = 0

    def __call__(self, status):
        self.calls += 1
        assert self.calls < 5000, "the recorder never finished"
        if status.holding:
            self.holds += 1
            return [teleop.key_event(pygame.K_RETURN)]
        key = self.plan.pop((status.attempt, status.step), None)
        if key is not None:
            return [teleop.key_event(key)]
        action = self.drive if self.drive is not None else expert_action(*status.env.unwrapped.robot_pose())
        return [teleop.key_event(ACTION_KEYS[action])]


def record(operator, obs="state", **kw):
    env = gym.make("uges/Monolith-v0", obs=obs, image_size=16)
    summary = teleop.TeleopSummary()
    try:
        eps = list(teleop.record_demonstrations(
            env, operator="alice", seed=kw.pop("seed", 7), event_source=operator, summary=summary,
            window_scale=0.25, **kw,
        ))
    finally:
        env.close()
    return eps, summary


def replay(ep, obs="state"):
    """Re-run an episode's actions from its seed: the recording must be what the env does."""
    env = gym.make("uges/Monolith-v0", obs=obs, image_size=16)
    try:
        o, _ = env.reset(seed=ep.seed)
        np.testing.assert_array_equal(o, ep.observations[0])
        for t, a in enumerate(ep.actions):
            o, r, term, trunc, _ = env.step(int(a))
            np.testing.assert_array_equal(o, ep.observations[t + 1])
            assert (r, term, trunc) == (ep.rewards[t], ep.terminations[t], ep.truncations[t])
    finally:
        env.close()


def test_expert_keys_give_successful_human_episodes():
    eps, summary = record(ExpertOperator(), episodes=3)
    assert len(eps) == 3
    assert [e.seed for e in eps] == [episode_seed(7, i) for i in range(3)]
    for e in eps:
        assert e.source == "human" and e.success and e.extra == {"operator": "alice"}
        assert e.terminations[-1] and not e.truncations.any() and 1 <= e.length < 100
        replay(e)
    assert (summary.kept, summary.successful, summary.attempts, summary.quit_early) == (3, 3, 3, False)
    assert summary.steps == sum(e.length for e in eps)


def test_discard_mid_episode_drops_it_and_moves_to_a_new_start():
    eps, summary = record(ExpertOperator(plan={(0, 3): pygame.K_BACKSPACE, (2, 1): pygame.K_DELETE}), episodes=2)
    # attempts 0 and 2 were discarded; the kept ones are attempts 1 and 3, each from its own start
    assert [e.seed for e in eps] == [episode_seed(7, 1), episode_seed(7, 3)]
    assert all(e.success for e in eps)
    assert (summary.discarded, summary.attempts, summary.kept) == (2, 4, 2)
    for e in eps:
        replay(e)


def test_rerecord_restarts_the_same_start():
    eps, summary = record(ExpertOperator(plan={(0, 2): pygame.K_r}), episodes=2)
    # attempt 0 was restarted as attempt 1 from the same seed, and recorded from its first step
    assert [e.seed for e in eps] == [episode_seed(7, 0), episode_seed(7, 1)]
    assert summary.re_recorded == 1 and summary.attempts == 3
    replay(eps[0])


def test_quit_keeps_completed_episodes_and_drops_the_partial_one():
    # two episodes completed, then two steps into the third, Esc
    op = ExpertOperator(plan={(2, 2): pygame.K_ESCAPE})
    eps, summary = record(op, successful=5)
    assert len(eps) == 2 and summary.quit_early and summary.kept == 2
    assert summary.steps == sum(e.length for e in eps)


def test_quit_before_anything_is_an_error():
    with pytest.raises(UgesError, match="nothing was written"):
        record(ExpertOperator(plan={(0, 0): pygame.K_q}), episodes=1)

    def close_window(status):
        return [pygame.event.Event(pygame.QUIT)]

    with pytest.raises(UgesError, match="before any episode"):
        record(close_window, episodes=1)


def test_successful_target_counts_successes_only():
    # attempt 0: drive backward until the arena is left (kept, unsuccessful); then the expert
    class BackThenExpert(ExpertOperator):
        def __call__(self, status):
            self.drive = BACKWARD if status.attempt == 0 else None
            return super().__call__(status)

    eps, summary = record(BackThenExpert(), successful=1)
    assert [e.success for e in eps] == [False, True]
    assert eps[0].terminations[-1] and eps[0].rewards.sum() == 0
    assert summary.kept == 2 and summary.successful == 1


def test_other_events_do_not_step():
    pressed = {"n": 0}

    def noisy(status):
        pressed["n"] += 1
        if pressed["n"] == 1:  # nothing here is an action
            return [pygame.event.Event(pygame.KEYUP, key=pygame.K_UP, mod=0), teleop.key_event(pygame.K_x),
                    pygame.event.Event(pygame.MOUSEMOTION, pos=(1, 1), rel=(1, 1), buttons=(0, 0, 0))]
        return ExpertOperator()(status)

    eps, _ = record(noisy, episodes=1)
    assert eps[0].success
    replay(eps[0])


def test_image_observations_are_recorded_and_shown():
    eps, _ = record(ExpertOperator(), obs="rgbd", episodes=1)
    ep = eps[0]
    assert ep.observations.shape[1:] == (4, 16, 16) and ep.observations.dtype == np.uint8
    replay(ep, obs="rgbd")


def test_bad_arguments():
    env = gym.make("uges/Monolith-v0")
    try:
        with pytest.raises(UgesError, match="exactly one"):
            next(teleop.record_demonstrations(env, operator="a", event_source=ExpertOperator()))
        with pytest.raises(UgesError, match="window-scale"):
            next(teleop.record_demonstrations(env, operator="a", episodes=1, window_scale=0,
                                              event_source=ExpertOperator()))
    finally:
        env.close()
    cheetah = gym.make("HalfCheetah-v5")
    try:
        with pytest.raises(UgesError, match="four Monolith actions"):
            next(teleop.record_demonstrations(cheetah, operator="a", episodes=1, event_source=ExpertOperator()))
    finally:
        cheetah.close()


def test_check_display(monkeypatch):
    for var in ("SDL_VIDEODRIVER", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(teleop.sys, "platform", "linux")
    with pytest.raises(UgesError, match="--policy scripted"):
        teleop.check_display()
    monkeypatch.setenv("DISPLAY", ":0")
    teleop.check_display()
    monkeypatch.delenv("DISPLAY")
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    teleop.check_display()


@pytest.mark.parametrize("obs, scale, operator", [("state", 1.0, "alice"), ("rgbd", 0.25, "a-very-long-operator-name" * 4)])
def test_status_text_fits_the_window(obs, scale, operator):
    # Every number at its widest: the text is wrapped at field boundaries, never cut at the edge.
    env = gym.make("uges/Monolith-v0", obs=obs, image_size=16)
    try:
        o, _ = env.reset(seed=0)
        window = teleop._Window(env, operator, scale)
        try:
            status = teleop.TeleopStatus(env=env, operator=operator, target=12345, target_kind="successful",
                                         attempt=99999, step=100, kept=12345, successful=12345,
                                         message="episode 12345 kept: no success in 100 steps")
            window.draw(status, o)
            screen = window.screen.get_rect()
            assert window.drawn_text and all(screen.contains(rect) for _, rect in window.drawn_text)
            text = "\n".join(t for t, _ in window.drawn_text)
            # the longest field ("monolith 127 deg right") stays whole on one line, not cut at the edge
            assert any(t.split("   ")[-1].startswith("monolith ") and t.endswith((" left", " right"))
                       for t, _ in window.drawn_text), text
            assert "target 12345 successful" in text and "step 100/100" in text
            assert len(window.drawn_text) <= window.text_lines  # the window was sized for it up front
        finally:
            window.close()
    finally:
        env.close()


def test_window_uses_sdl_software_framebuffer_and_restores_the_environment(monkeypatch):
    monkeypatch.delenv("SDL_FRAMEBUFFER_ACCELERATION", raising=False)
    seen = {}
    real_set_mode = pygame.display.set_mode

    def set_mode(*a, **kw):
        seen["accel"] = teleop.os.environ.get("SDL_FRAMEBUFFER_ACCELERATION")
        return real_set_mode(*a, **kw)

    monkeypatch.setattr(pygame.display, "set_mode", set_mode)
    record(ExpertOperator(), episodes=1)
    assert seen["accel"] == "0"
    assert "SDL_FRAMEBUFFER_ACCELERATION" not in teleop.os.environ


# --- the final result stays on screen ---


def test_the_window_holds_the_final_result_until_a_key_that_does_not_drive():
    seen = []

    def operator(status):
        if not status.holding:
            return ExpertOperator()(status)
        seen.append(status.message)
        # arrows, a d-pad press, a stick push and a key release do not close it: Space does
        return [[teleop.key_event(pygame.K_UP), teleop.key_event(pygame.K_a)],
                [pygame.event.Event(pygame.JOYHATMOTION, joy=0, instance_id=0, hat=0, value=(0, 1)),
                 pygame.event.Event(pygame.KEYUP, key=pygame.K_SPACE, mod=0)],
                [teleop.key_event(pygame.K_SPACE)]][len(seen) - 1]

    eps, summary = record(operator, episodes=2)
    assert len(eps) == 2 and summary.kept == 2
    assert len(seen) == 3 and seen[0].startswith("episode 2 kept: success in")  # the last result, still shown
    assert summary.steps == sum(e.length for e in eps)  # the keys pressed while holding did not step


def test_hold_lines_fit_the_window():
    env = gym.make("uges/Monolith-v0", image_size=16)
    try:
        o, _ = env.reset(seed=0)
        for device in ("keyboard", "gamepad"):
            window = teleop._Window(env, "alice", 0.25, device)
            try:
                status = teleop.TeleopStatus(env=env, operator="alice", target=3, target_kind="episodes", kept=3,
                                             successful=2, device=device, holding=True, step=100,
                                             message="episode 3 kept: no success in 100 steps")
                window.draw(status, o)
                text = "\n".join(t for t, _ in window.drawn_text)
                assert "done: 3 episodes kept (2 successful)" in text and teleop.HOLD_HELP in text
                assert len(window.drawn_text) <= window.text_lines  # sized for it up front
                screen = window.screen.get_rect()
                assert all(screen.contains(rect) for _, rect in window.drawn_text)
                assert ("d-pad / left stick" in text) == (device == "gamepad")
            finally:
                window.close()
    finally:
        env.close()


def test_no_hold_closes_at_once_and_quitting_never_holds():
    op = ExpertOperator()
    eps, _ = record(op, episodes=1, hold=False)
    assert len(eps) == 1 and op.holds == 0
    op = ExpertOperator(plan={(1, 2): pygame.K_ESCAPE})
    eps, summary = record(op, episodes=3)
    assert len(eps) == 1 and summary.quit_early and op.holds == 0
    op = ExpertOperator()
    record(op, episodes=1)
    assert op.holds == 1


# --- the gamepad: pygame's joystick API, a virtual pad attached to SDL ---

HAT = {LEFT: (-1, 0), RIGHT: (1, 0), FORWARD: (0, 1), BACKWARD: (0, -1)}
STICK = {LEFT: (0, -1.0), RIGHT: (0, 1.0), FORWARD: (1, -1.0), BACKWARD: (1, 1.0)}  # (axis, value); y is down


@pytest.fixture
def pad():
    from virtual_gamepad import VirtualGamepad

    pygame.display.init()  # SDL's event queue, as the window has it
    gamepad = VirtualGamepad()
    yield gamepad
    gamepad.close()


class PadOperator:
    """An event source: the expert's action as gamepad events, d-pad and stick by turns; ``plan`` gives buttons.

    The events are what SDL posts for the pad the recorder opened (its instance id), each
    push followed by its release (the d-pad back to the centre, the stick inside the dead zone).
    """

    def __init__(self, instance_id, plan=None):
        self.instance_id = instance_id
        self.plan = dict(plan or {})
        self.calls = 0

    def joy(self, kind, **kw):
        return pygame.event.Event(kind, joy=0, instance_id=self.instance_id, **kw)

    def __call__(self, status):
        self.calls += 1
        assert self.calls < 5000, "the recorder never finished"
        if status.holding:
            return [self.joy(pygame.JOYBUTTONDOWN, button=0)]  # A: any button closes the window
        button = self.plan.pop((status.attempt, status.step), None)
        if button is not None:
            return [self.joy(pygame.JOYBUTTONDOWN, button=button), self.joy(pygame.JOYBUTTONUP, button=button)]
        action = expert_action(*status.env.unwrapped.robot_pose())
        if self.calls % 2:
            return [self.joy(pygame.JOYHATMOTION, hat=0, value=HAT[action]),
                    self.joy(pygame.JOYHATMOTION, hat=0, value=(0, 0))]
        axis, value = STICK[action]
        return [self.joy(pygame.JOYAXISMOTION, axis=axis, value=value / 2),  # half way: not yet a step
                self.joy(pygame.JOYAXISMOTION, axis=axis, value=value),
                self.joy(pygame.JOYAXISMOTION, axis=axis, value=value * 0.5),  # wobble on the way back: no step
                self.joy(pygame.JOYAXISMOTION, axis=axis, value=0.0)]


def test_gamepad_drives_discards_and_rerecords(pad):
    instance = pygame.joystick.Joystick(pad.index).get_instance_id()
    op = PadOperator(instance, plan={(0, 3): 1, (2, 2): 3})  # B discards attempt 0, Y re-records attempt 2
    eps, summary = record(op, episodes=2, device="gamepad")
    # attempt 0 discarded, 1 kept, 2 restarted as 3 from the same start, 3 kept
    assert [e.seed for e in eps] == [episode_seed(7, 1), episode_seed(7, 2)]
    assert all(e.success and e.source == "human" for e in eps)
    assert (summary.discarded, summary.re_recorded, summary.kept) == (1, 1, 2)
    assert summary.extra["device"] == "gamepad" and summary.extra["gamepad"]
    for e in eps:
        replay(e)  # one push, one step: the recording is what the env did


def test_gamepad_back_quits_and_keys_still_work(pad):
    instance = pygame.joystick.Joystick(pad.index).get_instance_id()
    eps, summary = record(PadOperator(instance, plan={(1, 1): 6}), successful=3, device="gamepad")
    assert len(eps) == 1 and summary.quit_early
    eps, summary = record(ExpertOperator(plan={(1, 0): pygame.K_ESCAPE}), episodes=3, device="gamepad")
    assert len(eps) == 1 and summary.quit_early


def test_gamepad_reader_steps_once_per_push():
    from uges_cli.rollout.teleop_input import DISCARD, Gamepad

    reader = Gamepad(instance_id=5)

    def joy(kind, instance_id=5, **kw):
        return reader.command(pygame.event.Event(kind, joy=0, instance_id=instance_id, **kw))

    hat = pygame.JOYHATMOTION
    assert joy(hat, hat=0, value=(0, 1)) == FORWARD
    assert joy(hat, hat=0, value=(1, 0)) is None  # not through the centre: no second step
    assert joy(hat, hat=0, value=(0, 0)) is None and joy(hat, hat=0, value=(1, 1)) is None  # a diagonal is none
    assert joy(hat, hat=0, value=(0, 0)) is None and joy(hat, hat=0, value=(-1, 0)) == LEFT
    axis = pygame.JOYAXISMOTION
    assert joy(axis, axis=0, value=0.25) is None  # drift of a resting stick
    assert joy(axis, axis=1, value=0.9) == BACKWARD
    assert joy(axis, axis=1, value=1.0) is None and joy(axis, axis=1, value=0.4) is None  # still pushed
    assert joy(axis, axis=1, value=0.1) is None and joy(axis, axis=0, value=0.1) is None  # centred again
    assert joy(axis, axis=0, value=-0.7) == LEFT
    assert joy(axis, axis=3, value=-1.0) is None  # the right stick does nothing
    assert joy(pygame.JOYBUTTONDOWN, button=1) == DISCARD and joy(pygame.JOYBUTTONDOWN, button=0) is None
    assert joy(pygame.JOYBUTTONDOWN, instance_id=6, button=1) is None  # another pad
    assert reader.command(teleop.key_event(pygame.K_LEFT)) == LEFT  # keys work too


def test_gamepad_without_a_pad_is_an_error_before_the_window(monkeypatch):
    monkeypatch.setattr(pygame.joystick, "get_count", lambda: 0)
    opened = []
    monkeypatch.setattr(teleop, "_Window", lambda *a, **k: opened.append(a))
    with pytest.raises(UgesError, match="no gamepad found.*--device keyboard"):
        record(ExpertOperator(), episodes=1, device="gamepad")
    assert not opened
    with pytest.raises(UgesError, match="keyboard, gamepad"):
        record(ExpertOperator(), episodes=1, device="joystick")


# --- the real path: an X server (Xvfb) with Mesa, MuJoCo's EGL renderer, the keyboard queue ---

_XVFB_DRIVER = r'''
import sys, threading, time
import gymnasium as gym, pygame
import uges_cli
from uges_cli.rollout import teleop

keys = [int(k) for k in sys.argv[1].split(",")]
env = gym.make("uges/Monolith-v0", obs="rgbd", image_size=32)

seen = {}

def press():
    # The operator: wait for the window, then type one key per step into SDL's queue.
    while not (pygame.display.get_init() and pygame.display.get_surface()):
        time.sleep(0.05)
    seen["driver"] = pygame.display.get_driver()
    for k in keys:
        pygame.event.post(teleop.key_event(k))
        time.sleep(0.02)

holding = threading.Event()
real_hold = teleop._hold


def hold(*a, **kw):  # only to know when the result is on screen; the real hold runs
    holding.set()
    return real_hold(*a, **kw)


def dismiss():
    holding.wait(60)
    time.sleep(0.2)
    seen["held"] = pygame.display.get_surface() is not None  # the window is still open on the result
    pygame.event.post(teleop.key_event(pygame.K_RETURN))


teleop._hold = hold
threading.Thread(target=press, daemon=True).start()
threading.Thread(target=dismiss, daemon=True).start()
eps = list(teleop.record_demonstrations(env, operator="xvfb", seed=3, episodes=1, window_scale=0.5))
print("driver:", seen["driver"], "actions:", ",".join(str(int(a)) for a in eps[0].actions),
      "success:", eps[0].success, "held:", seen["held"])
'''


def expert_keys(seed):
    """The pygame keys of the scripted expert's episode from ``seed``'s first start pose."""
    env = gym.make("uges/Monolith-v0")
    try:
        env.reset(seed=episode_seed(seed, 0))
        keys, actions, done = [], [], False
        while not done:
            a = expert_action(*env.unwrapped.robot_pose())
            keys.append(ACTION_KEYS[a])
            actions.append(a)
            _, _, term, trunc, _ = env.step(a)
            done = term or trunc
        return keys, actions
    finally:
        env.close()


def test_recorder_on_an_x_server_with_mesa_reads_the_keyboard_queue(xvfb_env):
    # Before the fix this died at the first frame with "BadAccess ... X_GLXMakeCurrent" (exit 1).
    import subprocess
    import sys

    keys, actions = expert_keys(3)
    r = subprocess.run([sys.executable, "-c", _XVFB_DRIVER, ",".join(map(str, keys))], env=xvfb_env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "X Error" not in r.stderr
    assert f"driver: x11 actions: {','.join(map(str, actions))} success: True held: True" in r.stdout
