"""``uges mix``'s options, declared once (see :mod:`uges_cli.config.schema`)."""

from __future__ import annotations

from dataclasses import dataclass

from uges_cli.config.schema import MAX_EPISODES, MAX_LIST, MAX_SEED, check_bounds, option
from uges_cli.errors import UgesError, UsageError


def parse_counts(values: list[str] | None) -> list[int]:
    """``["10,20", "30"]`` -> ``[10, 20, 30]``: an option given repeatedly or comma-separated."""
    out = []
    for v in values or []:
        for part in v.split(","):
            part = part.strip()
            if not part.lstrip("+-").isdigit():
                raise UsageError(f"--expert-trajectories takes whole numbers, got {part!r}")
            out.append(int(part))
    return out


@dataclass
class MixConfig:
    """Options of ``uges mix`` (each field's help says what it is).

    ``expert_trajectories`` with several values makes a sweep, one dataset each;
    empty: the largest mix the sources allow.
    """

    soa: str = option(help="The sub-optimal agent's dataset: a name in --run-dir, an id, or a path.")
    expert: str = option(help="The expert (human) dataset: a name in --run-dir, an id, or a path.")
    ratio: str | None = option(None, help="SOA:expert in successful trajectories, e.g. 5:1 or 3:2 "
                                          "\\[default: 5:1].")
    expert_trajectories: list[int] = option(
        factory=list, cli_type=list[str], cli_default=None, parse=parse_counts, metavar="K,K...",
        help="Successful expert trajectories (the SOA count follows from the ratio). Several values "
             "(repeat the option or 10,20,30) make a sweep: one dataset each, named NAME-eK. "
             "\\[default: the largest mix]", positive=True, maximum=MAX_EPISODES, max_items=MAX_LIST)
    soa_trajectories: int | None = option(
        None, help="Successful SOA trajectories (the expert count follows from the ratio). With "
                   "--expert-trajectories and no --ratio, both sizes are fixed.", positive=True,
        maximum=MAX_EPISODES)
    include_unsuccessful: bool = option(
        False, help="Also keep the unsuccessful episodes met while drawing the successful ones.")
    seed: int = option(0, help="Seed of the random choice of episodes.", minimum=0, maximum=MAX_SEED)
    name: str = option("mix", help="Dataset name in the run (a sweep appends -eK).")
    force: bool = option(False, help="Replace datasets of the same names.")

    def validate(self) -> None:
        """Raise UsageError on inconsistent options (before anything is read or written)."""
        from uges_cli.data.minari_ids import dataset_id_for
        from uges_cli.data.mixing import parse_ratio

        check_bounds(self)  # first: every number in its declared range, whatever the other options
        if not self.soa or not self.expert:
            raise UsageError("give both --soa and --expert datasets")
        if self.ratio is not None:
            parse_ratio(self.ratio)
            if self.soa_trajectories is not None and self.expert_trajectories:
                raise UsageError(
                    "give --ratio with at most one of --soa-trajectories and --expert-trajectories "
                    "(with both sizes, their ratio is the mix's)"
                )
        for k in self.expert_trajectories:
            if k <= 0:
                raise UsageError(f"--expert-trajectories must be positive numbers, got {k}")
        if len(set(self.expert_trajectories)) != len(self.expert_trajectories):
            raise UsageError(f"--expert-trajectories has repeated values: {self.expert_trajectories}")
        if self.seed < 0:
            raise UsageError(f"--seed must be 0 or more, got {self.seed}")
        try:
            dataset_id_for(self.name)
        except UgesError as exc:
            raise UsageError(str(exc)) from None

    def output_names(self) -> list[str]:
        """The dataset names this config writes, in order."""
        from uges_cli.data.mixing import sweep_name

        if len(self.expert_trajectories) > 1:
            return [sweep_name(self.name, k) for k in self.expert_trajectories]
        return [self.name]
