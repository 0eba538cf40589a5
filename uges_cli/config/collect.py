"""``uges collect``'s options (and ``collect --import``'s), declared once (see :mod:`uges_cli.config.schema`).

The fields keep the order they had, because ``asdict`` of a config is part of
what a run records. The command line (:class:`CollectCommand`) adds the options
that are not part of a collection's record (``--obs``, ``--image-size`` go into
``env_options``; ``--import`` and ``--label`` make it an import) and lists them
all in the order of :data:`CLI_ORDER`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from uges_cli.config.schema import (
    MAX_ENVS,
    MAX_EPISODES,
    MAX_IMAGE_SIZE,
    MAX_SEED,
    MAX_STEPS,
    check_bounds,
    option,
)
from uges_cli.errors import UgesError, UsageError

MONOLITH_ID = "uges/Monolith-v0"
_LABEL_RE = re.compile(r"^[A-Za-z0-9][-\w]*$")
#: Options of ``CollectConfig`` that only the trained agents (``--policy soa`` or ``expert``) take
#: (``device`` also ``--policy human``, where it is the input device).
AGENT_OPTIONS = ("target", "agent", "agent_steps", "optimal", "agent_name", "device")
#: The agent options that train an agent (meaningless with ``--agent``, which uses one as it is).
TRAIN_OPTIONS = ("agent_steps", "agent_name", "device")
#: Env ids whose action space is known without making the env (True: Box, SAC; False: discrete, QR-DQN).
KNOWN_CONTINUOUS = {MONOLITH_ID: False, "HalfCheetah-v5": True, "Ant-v5": True}
#: Env ids whose success reporting is known without making the env (True: ``info["is_success"]``;
#: False: a dense task, where only ``--success-return`` defines success). Others are probed.
KNOWN_REPORTS_SUCCESS = {MONOLITH_ID: True, "HalfCheetah-v5": False, "Ant-v5": False}
DEFAULT_TARGET = 0.6
#: ``--human-model``: the models of a human demonstrator ``--policy human-model`` has
#: (:mod:`uges_cli.envs.monolith_operators`, :mod:`uges_cli.envs.monolith_human`).
HUMAN_MODELS = ("operators", "plan-follower")
#: ``--operators``: the modelled operators (:data:`uges_cli.envs.monolith_operators.OPERATORS`,
#: which a test holds to these names), named here so that the options need not import the env.
OPERATOR_NAMES = ("careful", "quick", "hesitant")


def recorded_collect_config(saved: dict[str, Any]) -> dict[str, Any]:
    """A collect config as a run recorded it, with what older releases meant by the keys they did not record.

    Before ``--human-model`` existed the human model was the plan-follower, so a
    ``human-model`` collection recorded without it was one: it stays current for a
    recipe that asks for ``human_model = "plan-follower"`` and is refused for the operators.
    """
    if saved.get("policy") == "human-model" and "human_model" not in saved:
        return {**saved, "human_model": "plan-follower", "operators": None}
    return saved


def check_env_options(env_options: dict[str, Any]) -> None:
    """Raise UsageError for a Monolith ``--obs`` or ``--image-size`` the env would refuse."""
    obs = env_options.get("obs")
    if obs is not None:
        from uges_cli.envs.monolith import OBS_MODES

        if obs not in OBS_MODES:
            raise UsageError(f"--obs must be one of {', '.join(OBS_MODES)}, got {obs!r}")
    size = env_options.get("image_size")
    if size is not None and (isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= MAX_IMAGE_SIZE):
        raise UsageError(f"--image-size must be a whole number of pixels in [1, {MAX_IMAGE_SIZE}], got {size!r}")


def check_dataset_name(name: str | None, flag: str = "--name") -> None:
    """Raise UsageError for a dataset name Minari ids (and safe folder names) do not allow."""
    if name is None:
        return
    from uges_cli.data.minari_ids import dataset_id_for

    try:
        dataset_id_for(name)
    except UgesError as exc:
        raise UsageError(f"{flag}: {exc}") from None


def for_policy(policies: str, help: str, default: Any = None, **bounds: Any) -> Any:
    """An option that only some policies take: its help starts with ``--policy POLICIES:``.

    Its value is checked with every policy (``bounds``, as :func:`~uges_cli.config.schema.option`'s).
    """
    return option(default, help=f"--policy {policies}: {help}", **bounds)


@dataclass
class CollectConfig:
    """Options of ``uges collect`` (each field's help says what it is).

    ``lockstep_envs`` (recipes only): ``soa``/``expert`` episodes rolled out side
    by side, one batched forward pass per step for all of them.
    """

    env: str = option(MONOLITH_ID, help="Gymnasium env id: uges/Monolith-v0, HalfCheetah-v5, Ant-v5 \\[default: "
                      "uges/Monolith-v0; with --import: the env the dataset records].")
    policy: str = option(
        "scripted", help="Who acts: random | scripted | soa (a sub-optimal agent, trained first unless --agent or "
        "a matching one in RUN/agents: QR-DQN on Monolith, a SAC snapshot on MuJoCo) | expert (MuJoCo: the fully "
        "trained SAC agent) | human-model (modelled human operators: --human-model) | human (a person at the "
        "keyboard or a gamepad, in a window) \\[default: scripted].")
    episodes: int | None = option(None, help="Collect exactly this many episodes.", positive=True,
                                  maximum=MAX_EPISODES)
    successful: int | None = option(None, help="Collect until this many successful trajectories.", positive=True,
                                    maximum=MAX_EPISODES)
    max_episodes: int | None = option(
        None, help="With --successful: give up after this many episodes \\[default: 50 x N].", positive=True,
        maximum=50 * MAX_EPISODES)
    seed: int = option(0, help="Base seed; the same seed gives the same dataset (human: the same start poses) "
                       "\\[default: 0].", minimum=0, maximum=MAX_SEED)
    env_options: dict[str, Any] = option(factory=dict, cli=False)
    name: str | None = option(None, help="Dataset name in the run \\[default: the policy's name; with --import: "
                              "the label].")
    force: bool = option(False, help="Replace a dataset of the same name.")
    success_return: float | None = option(
        None, help="Dense tasks: an episode succeeds when its return reaches this.")
    author: str | None = option(None, help="Recorded in the dataset \\[default: your login; --import: the "
                                "source's author].")
    operator: str | None = for_policy(
        "human", "who drives; stored with every episode and as the dataset's author \\[default: your login]. "
        "With --import: the operator label of every imported episode.")
    window_scale: float = for_policy("human", "size of the window's views, 1 = 256 pixels \\[default: 1].", 1.0,
                                     interval=(0, 4, "(]"))
    target: float | None = for_policy(
        "soa", "train the agent to this fraction of optimal, in (0, 1]; accepted: target..target+0.15 (MuJoCo: of "
        "the share (R - R_random)/(R_ref - R_random)) \\[default: 0.6].", interval=(0, 1, "(]"),
        domain="a fraction of optimal")
    agent: str | None = for_policy(
        "soa|expert", "collect with this trained agent (QR-DQN: agent.pt or its folder; SAC: its folder); nothing "
        "is trained.")
    agent_steps: int | None = for_policy(
        "soa|expert", "training budget in env steps \\[default: 100000 for QR-DQN, 1000000 for SAC].",
        positive=True, maximum=MAX_STEPS)
    optimal: float | None = for_policy(
        "soa|expert", "the optimal mean return \\[default: the env's reference; Monolith: the scripted expert's "
        "measured success rate; MuJoCo: R_ref, e.g. a D4RL reference score, default the trained expert's measured "
        "return].")
    agent_name: str | None = for_policy(
        "soa|expert", "the agent's folder RUN/agents/NAME, reused when it matches env, obs, target and optimal "
        "(SAC: env, options, seed and --agent-steps) \\[default: soa; SAC: sac].")
    device: str | None = option(
        None, help="--policy human: what the operator drives with, keyboard | gamepad \\[default: keyboard]. "
        "--policy soa|expert on MuJoCo: torch device of the SAC training, cpu or cuda \\[default: cpu].")
    lockstep_envs: int = option(16, cli=False, positive=True, maximum=MAX_ENVS)
    hold: bool = option(
        True, flag="--hold/--no-hold",
        help="--policy human: keep the window on the result of the last episode until a key (not one that "
             "drives) or a gamepad button is pressed.",
        off_help="--policy human: close the window as soon as the last episode is kept.")
    human_model: str | None = for_policy(
        "human-model", "operators (modelled operators, each driving by a plan of its own, 78-89% success) | "
        "plan-follower (the scripted expert's plan driven with slips, about 95% success: the only model of "
        "earlier releases) \\[default: operators].")
    operators: str | None = for_policy(
        "human-model", f"with --human-model operators: who drives, mix (all of {', '.join(OPERATOR_NAMES)}, one "
        f"drawn per episode from its seed) or some of them, e.g. careful,quick; each episode's operator label "
        f"names its driver \\[default: mix].")

    def __post_init__(self) -> None:
        # The human model's defaults are resolved here, so that the config a run records names
        # them and a dataset is current only for the model that made it (see recorded_collect_config).
        if self.policy == "human-model":
            if self.human_model is None:
                self.human_model = "operators"
            if self.human_model == "operators" and self.operators is None:
                self.operators = "mix"

    def operator_names(self) -> tuple[str, ...] | None:
        """The operators ``--operators`` names (all for ``mix``), in the order of OPERATOR_NAMES; None without it."""
        if self.operators is None:
            return None
        if self.operators.strip() == "mix":
            return OPERATOR_NAMES
        return tuple(n.strip() for n in self.operators.split(","))

    def _validate_human_model(self) -> None:
        if self.policy != "human-model":
            for flag, value in (("--human-model", self.human_model), ("--operators", self.operators)):
                if value is not None:
                    raise UsageError(f"{flag} is for --policy human-model")
            return
        if self.human_model not in HUMAN_MODELS:
            raise UsageError(f"--human-model must be one of {', '.join(HUMAN_MODELS)}, got {self.human_model!r}")
        if self.human_model != "operators":
            if self.operators is not None:
                raise UsageError(f"--operators is for --human-model operators, not {self.human_model}")
            return
        names = self.operator_names()
        unknown = [n for n in names if n not in OPERATOR_NAMES]
        if unknown or not names:
            raise UsageError(f"--operators must be mix or a comma-separated list of {', '.join(OPERATOR_NAMES)}, "
                             f"got {self.operators!r}")
        if len(set(names)) != len(names):
            raise UsageError(f"--operators names an operator twice: {self.operators!r}")

    def validate(self) -> None:
        """Raise UsageError on bad or inconsistent options (UgesError: ``human`` without a display).

        Everything is checked before anything touches the disk.
        """
        from uges_cli.rollout.policies import COLLECT_POLICIES

        check_bounds(self)  # first: every number in its declared range, whatever the policy
        check_env_options(self.env_options)
        if self.policy not in COLLECT_POLICIES:
            raise UsageError(f"unknown policy {self.policy!r} (known: {', '.join(COLLECT_POLICIES)})")
        if (self.episodes is None) == (self.successful is None):
            raise UsageError("give exactly one of --episodes and --successful")
        check_dataset_name(self.name)
        if KNOWN_REPORTS_SUCCESS.get(self.env) is False:
            self.check_success_defined(reports_success=False)
        self._validate_agent()
        self._validate_human_model()
        if self.policy != "human":
            if self.operator is not None:
                modelled = "; the modelled ones are --operators" if self.policy == "human-model" else ""
                raise UsageError(f"--operator is for --policy human (use --author for other policies{modelled})")
            if self.window_scale != 1.0:
                raise UsageError("--window-scale is for --policy human")
            if not self.hold:
                raise UsageError("--no-hold is for --policy human")
            return
        if self.max_episodes is not None:
            raise UsageError("--max-episodes does not apply to --policy human (the operator stops with Esc or Q)")
        if self.operator is not None and self.author is not None and self.operator != self.author:
            raise UsageError("for --policy human the operator is the author: give --operator only")
        if self.operator is not None and not self.operator.strip():
            raise UsageError("--operator must not be empty")
        if not 0 < self.window_scale <= 4:
            raise UsageError(f"--window-scale must be in (0, 4], got {self.window_scale}")
        from uges_cli.rollout.teleop import check_display
        from uges_cli.rollout.teleop_input import check_device

        if self.device is not None:
            check_device(self.device)
        check_display()  # before anything is made: no display, no session

    def _validate_agent(self) -> None:
        human_device = ("device",) if self.policy == "human" else ()  # checked with the human options
        given = [f"--{k.replace('_', '-')}" for k in AGENT_OPTIONS
                 if getattr(self, k) is not None and k not in human_device]
        if self.policy not in ("soa", "expert"):
            if given:
                only = "soa, expert or human" if given == ["--device"] else "soa or expert"
                raise UsageError(f"{', '.join(given)}: only for --policy {only}")
            return
        if self.policy == "expert" and self.env == MONOLITH_ID:
            raise UsageError(f"--policy expert is a SAC agent for MuJoCo envs (HalfCheetah-v5, Ant-v5); "
                             f"the expert of {MONOLITH_ID} is --policy scripted")
        if self.policy == "expert" and self.target is not None:
            raise UsageError("--target: only for --policy soa (the expert is the final snapshot of the training)")
        t = self.target
        if t is not None and (not isinstance(t, (int, float)) or not math.isfinite(t) or not 0 < t <= 1):
            raise UsageError(f"--target must be a fraction of optimal in (0, 1], got {t}")
        if self.agent is not None:
            train_only = [f"--{k.replace('_', '-')}" for k in TRAIN_OPTIONS if getattr(self, k) is not None]
            if train_only:
                raise UsageError(f"{', '.join(train_only)}: these train an agent; --agent uses one as it is")
        if self.agent_steps is not None and self.agent_steps <= 0:
            raise UsageError(f"--agent-steps must be a positive number, got {self.agent_steps}")
        if self.optimal is not None and not math.isfinite(self.optimal):
            raise UsageError(f"--optimal must be a finite mean return, got {self.optimal}")
        if self.device is not None:
            if not self.device.strip():
                raise UsageError("--device must not be empty")
            from uges_cli.config.train import check_device

            check_device(self.device)
        continuous = KNOWN_CONTINUOUS.get(self.env)
        if continuous is not None:
            self.check_agent_kind(continuous)
        if self.agent_name is not None and not _LABEL_RE.match(self.agent_name):
            raise UsageError(f"--agent-name must be a word of letters, digits, '-' or '_', got {self.agent_name!r}")
        if self.lockstep_envs < 1:
            raise UsageError(f"lockstep_envs must be >= 1, got {self.lockstep_envs}")

    def check_env(self) -> None:
        """The checks that need the env itself, made once and closed again (nothing is written).

        The env exists and takes ``env_options``, the policy exists for it, the agent kind
        fits its actions (:meth:`check_agent_kind`), ``--successful`` can count (an env not
        known to report success is reset and stepped once, seeded, to see), and ``--agent``
        names something that exists. A recipe runs these for every ``[collect]`` table
        before its run directory is touched; ``uges collect`` before it writes.

        Raises:
            UsageError: the first of these that fails. UgesError: ``--agent`` names nothing.
        """
        from pathlib import Path

        import gymnasium as gym

        from uges_cli.envs.make import make_env
        from uges_cli.rollout.policies import check_policy_env

        env = make_env(self.env, **self.env_options)
        try:
            check_policy_env(self.policy, env)
            continuous = isinstance(env.action_space, gym.spaces.Box)
            self.check_agent_kind(continuous)
            if self.agent is not None and not Path(self.agent).exists():
                raise UgesError(f"no {'SAC ' if continuous else ''}agent at {self.agent} (no such file or folder)")
            if self.successful is not None and self.success_return is None and self.env not in KNOWN_REPORTS_SUCCESS:
                _, info = env.reset(seed=0)
                env.action_space.seed(0)
                step_info = {} if "is_success" in info else env.step(env.action_space.sample())[4]
                self.check_success_defined(reports_success="is_success" in info or "is_success" in step_info)
        finally:
            env.close()

    def check_success_defined(self, reports_success: bool) -> None:
        """Refuse ``--successful N`` where no episode could count: a dense task without ``--success-return``.

        Raises:
            UsageError: ``successful`` given, ``success_return`` not, on an env that
                reports no ``info["is_success"]`` (``reports_success`` False).
        """
        if self.successful is None or self.success_return is not None or reports_success:
            return
        raise UsageError(f"--successful counts successful episodes, but {self.env} reports no success (a dense "
                         f"task): give --success-return X (an episode succeeds when its return reaches X), or "
                         f"--episodes N")

    def check_agent_kind(self, continuous: bool) -> None:
        """The checks of ``soa``/``expert`` that depend on the agent: SAC (Box actions) or QR-DQN (discrete).

        Raises:
            UsageError: ``expert`` on a discrete env; for QR-DQN, ``--target`` or
                ``--optimal`` with ``--agent`` (they train one), an ``--optimal`` that
                is not positive, or ``--device``.
        """
        if self.policy not in ("soa", "expert") or continuous:
            return  # SAC: --target and --optimal choose a snapshot, also of a given --agent
        if self.policy == "expert":
            raise UsageError(f"--policy expert is a SAC agent and needs continuous (Box) actions; {self.env} has "
                             f"discrete ones (use --policy soa or scripted)")
        if self.agent is not None:
            train_only = [f"--{k}" for k in ("target", "optimal") if getattr(self, k) is not None]
            if train_only:
                raise UsageError(f"{', '.join(train_only)}: these train an agent; --agent uses one as it is")
        if self.optimal is not None and self.optimal <= 0:
            raise UsageError(f"--optimal must be a positive mean return, got {self.optimal}")
        if self.device is not None:
            raise UsageError("--device: only for SAC agents (MuJoCo envs); the QR-DQN SOA trains on the CPU")


@dataclass
class ImportConfig:
    """Options of ``uges collect --import``.

    Attributes:
        source: a dataset folder, or a Minari id under the local Minari root.
        label: the ``source`` label every imported episode gets (``human``, ``soa``...).
        env: check the spaces against this env (default: the env spec the
            dataset records, if any) and record its spec in the copy.
        env_options: keyword arguments for that env (``obs``, ``image_size``...).
        name: dataset name in the run; default the label.
        force: replace a dataset of the same name.
        success_return: an episode succeeds when its return reaches this
            (otherwise see :mod:`uges_cli.data.importing`).
        author: recorded in the copy; default the source's author, else the login name.
        operator: the ``operator`` label of every imported episode (default: the source's own, if any).
        reward: a LeRobot dataset's rewards, by a rule of
            :data:`uges_cli.data.lerobot_format.REWARD_RULES` (needed where it has no ``next.reward``).
    """

    source: str
    label: str
    env: str | None = None
    env_options: dict[str, Any] = option(factory=dict, cli=False)
    name: str | None = None
    force: bool = False
    success_return: float | None = None
    author: str | None = None
    operator: str | None = None
    reward: str | None = None

    def validate(self) -> None:
        """Raise UsageError on bad options."""
        if not self.source or not str(self.source).strip():
            raise UsageError("--import needs a dataset path or a Minari dataset id")
        if not self.label or not _LABEL_RE.match(self.label):
            raise UsageError(
                f"--label must be a word of letters, digits, '-' or '_' (e.g. human, soa), got {self.label!r}"
            )
        if self.operator is not None and not self.operator.strip():
            raise UsageError("--operator must not be empty")
        if self.reward is not None:
            from uges_cli.data.lerobot_format import REWARD_RULES

            if self.reward not in REWARD_RULES:
                raise UsageError(f"--reward must be one of {', '.join(REWARD_RULES)}, got {self.reward!r}")
        check_env_options(self.env_options)
        check_dataset_name(self.name)
        check_bounds(self)


@dataclass
class CollectCommand(CollectConfig):
    """``uges collect``'s command line (and ``--config`` file): CollectConfig's options and these."""

    obs: str | None = option(None, help="Monolith observations: state | depth | rgb | rgbd \\[default: state].")
    image_size: int | None = option(None, help="Monolith camera image side in pixels \\[default: 48].",
                                    interval=(1, MAX_IMAGE_SIZE, "[]"))
    import_source: str | None = option(
        None, flag="--import", help="Import this dataset instead of collecting: a Minari dataset folder or an id "
        "under MINARI_DATASETS_PATH (else ~/.minari/datasets), or a LeRobot v3 dataset folder (state "
        "observations). Nothing is downloaded.")
    label: str | None = option(None, help="With --import: the source label every episode gets (human, soa, ...).")
    reward: str | None = option(
        None, help="With --import of a LeRobot dataset without next.reward: success-at-end (1 at the last frame "
        "of each successful episode, every episode unless next.success says otherwise) | zero.")


#: The order ``uges collect --help`` lists the options in (``run_dir`` is the command's own).
CLI_ORDER = ["env", "policy", "episodes", "successful", "max_episodes", "seed", "obs", "image_size", "name",
             "success_return", "author", "operator", "window_scale", "hold", "human_model", "operators",
             "import_source", "label", "reward", "target", "agent", "agent_steps", "optimal", "agent_name", "device", "force",
             "run_dir"]


def collect_config(given: dict[str, Any]) -> CollectConfig | ImportConfig:
    """The config of one ``uges collect`` call: an import (``--import``) or a collection.

    Args:
        given: the :class:`CollectCommand` options the user gave (``--config`` file and command line).

    Raises:
        UsageError: options of one kind given to the other, or ``--import`` without ``--label``.
    """
    from dataclasses import fields

    given = dict(given)
    obs, image_size = given.pop("obs", None), given.pop("image_size", None)
    import_source, label = given.pop("import_source", None), given.pop("label", None)
    reward = given.pop("reward", None)
    env_options = {**given.pop("env_options", {}),
                   **{k: v for k, v in (("obs", obs), ("image_size", image_size)) if v is not None}}
    if import_source is None:
        if label is not None:
            raise UsageError("--label is for --import (collected episodes are labelled with their policy)")
        if reward is not None:
            raise UsageError("--reward is for --import of a LeRobot dataset (collected episodes have the env's rewards)")
        return CollectConfig(env_options=env_options, **given)
    from uges_cli.config.schema import flag_of

    importable = {f.name for f in fields(ImportConfig)}
    not_for_import = [flag_of(f) for f in fields(CollectConfig) if f.name in given and f.name not in importable]
    if not_for_import:
        raise UsageError(f"{', '.join(not_for_import)}: not with --import (it copies every episode of the dataset)")
    if label is None:
        raise UsageError("--import needs --label, the source label of its episodes (e.g. human or soa)")
    return ImportConfig(source=import_source, label=label, env_options=env_options, reward=reward, **given)
