"""Videos: MP4 and GIF by extension, both Monolith views, captions, motion between steps, RecordVideo naming."""

import importlib.util

import gymnasium as gym
import numpy as np
import pytest

from uges_cli.envs.monolith import FORWARD, LEFT
from uges_cli.errors import UgesError, UsageError
from uges_cli.rollout import video
from uges_cli.rollout.core import BatchFunction, run_episodes

needs_mp4 = pytest.mark.skipif(importlib.util.find_spec("imageio_ffmpeg") is None,
                               reason="the video extra (imageio-ffmpeg) is not installed")
SHORT = {"obs": "state", "max_episode_steps": 4}


def turn_then_forward(obs):
    return np.array([LEFT if o[0] > 0 else FORWARD for o in obs])


def test_video_path_names():
    assert video.video_path("out.MP4").name == "out.MP4"
    assert video.video_path("clips/") == video.Path("clips") / "rl-video-episode-0.mp4"
    with pytest.raises(UsageError, match=r"must end in \.gif or \.mp4"):
        video.video_path("out.avi")


@needs_mp4
def test_folder_gets_record_video_name(tmp_path):
    dest, frames, _ = video.record_episode(turn_then_forward, "uges/Monolith-v0", SHORT, tmp_path, seed=0)
    assert dest == tmp_path / "rl-video-episode-0.mp4" and dest.stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rl-video-episode-0.mp4"]  # no temp file left


@needs_mp4
def test_mp4_has_both_views_motion_between_steps_and_the_evaluations_return(tmp_path):
    import imageio.v2 as iio

    dest, frames, ret = video.record_episode(turn_then_forward, "uges/Monolith-v0", SHORT, tmp_path / "a.mp4",
                                             seed=3)
    env = gym.make("uges/Monolith-v0", **SHORT)
    (want,) = run_episodes([env], BatchFunction(turn_then_forward), lambda r: r.running_return, lambda _: False,
                           seed=3, episodes=1)
    env.close()
    assert ret == want  # the first episode of an evaluation with the same seed
    reader = iio.get_reader(dest)
    assert reader.get_meta_data()["fps"] == video.FPS
    got = [np.asarray(f) for f in reader]
    reader.close()
    assert len(got) == frames
    # 4 steps of 0.6-1.2 s of simulated time, a frame per 0.2 s: in-between frames, not 5 stills
    assert 4 * 3 + 1 <= frames <= 4 * 6 + 1
    h, w = got[0].shape[:2]
    assert h % 2 == 0 and w % 2 == 0 and w >= 2 * video.VIEW_PIXELS  # two views side by side
    # consecutive frames differ (the robot moves), but not by a whole step's jump each time
    diffs = [np.abs(a.astype(int) - b).mean() for a, b in zip(got, got[1:])]
    assert sum(d > 0.05 for d in diffs) >= frames // 2


def test_captions_say_step_action_reward_and_return():
    frames = []
    env = video.EpisodeVideo(gym.make("uges/Monolith-v0", **SHORT), frames.append)
    try:
        env.reset(seed=0)
        assert env._caption() == "step 0/4   start   return 0.00"
        env.step(FORWARD)
        assert env._caption(FORWARD, 0.0) == "step 1/4   action FORWARD   reward +0.00   return 0.00"
    finally:
        env.close()
    assert len({f.shape for f in frames}) == 1 and len(frames) > 2
    assert video.action_text(gym.make("HalfCheetah-v5"), np.array([0.5, -1, 0, 0, 0, 0.25, 1.0])) == \
        "[+0.50 -1.00 +0.00 +0.00 +0.00 +0.25 ...]"


def test_gif_by_extension(tmp_path):
    from PIL import Image

    dest, frames, _ = video.record_episode(turn_then_forward, "uges/Monolith-v0", SHORT, tmp_path / "a.gif", seed=0)
    with Image.open(dest) as im:
        assert im.format == "GIF"
        assert im.n_frames == frames >= 4


def test_other_envs_use_their_own_frames(tmp_path):
    # HalfCheetah: one frame per 0.05 s step, from its body-tracking camera
    dest, frames, ret = video.record_episode(lambda o: np.zeros((len(o), 6)), "HalfCheetah-v5",
                                             {"max_episode_steps": 3}, tmp_path / "c.gif", seed=0)
    assert frames == 2 and np.isfinite(ret)  # reset + 3 steps = 4 frames; the GIF keeps every other


def test_missing_encoder_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "imageio_ffmpeg" else real(n, *a))
    with pytest.raises(UgesError, match=r"pip install 'uges\[video\]'") as e:
        video.record_episode(turn_then_forward, "uges/Monolith-v0", SHORT, tmp_path / "a.mp4", seed=0)
    assert "\n" not in str(e.value)
    assert list(tmp_path.iterdir()) == []


def test_failure_mid_episode_leaves_nothing(tmp_path):
    calls = []

    def broken(obs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("policy failed")
        return turn_then_forward(obs)

    (tmp_path / "keep.gif").write_bytes(b"old")
    with pytest.raises(RuntimeError, match="policy failed"):
        video.record_episode(broken, "uges/Monolith-v0", SHORT, tmp_path / "keep.gif", seed=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.gif"]
    assert (tmp_path / "keep.gif").read_bytes() == b"old"
